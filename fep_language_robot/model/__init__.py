"""The free-energy model of the paper: vision, proprioception, language and the associative PV-RNN.

``network.Model`` wires the pathways; ``loss`` holds the three free energies (training eq. 31,
``free_energy``; planning eq. 29, ``goal_free_energy``; description eq. 30,
``observation_free_energy``); ``config.load_config`` reads a preset.
"""
