"""The free-energy model of the paper: vision, proprioception, language and the associative PV-RNN.

``network.Model`` wires the pathways; ``loss.free_energy`` computes the terms of equation 31;
``config.load_config`` reads a preset.
"""
