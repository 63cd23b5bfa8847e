"""Training's parts by role; ``fep_language_robot.train`` is the loop that uses them."""
