"""The shared basics: task language, joints, atomic files, node start-up, episode markers, rates.

Every other module of both packages may import these; they import nothing else of the project.
"""
