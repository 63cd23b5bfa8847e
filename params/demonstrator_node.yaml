# demonstrator_node: performs sentences from /demo/command (see fep_sim_bridge/demonstrator_node.py).
/**:  # any node name, so that __node:= renames keep these values
  ros__parameters:
    seed: 0               # first scene seed; a plain sentence gets seed + its earlier count
    grid: train           # train (10x10) or test (8x8) object positions
    T: 50                 # frames per demo at 10 Hz: an episode lasts (T - 1) / 10 s
    reset_sim: true       # lay out the scene for every demo (sim_node params + /sim/reset)
    sim_node: sim_node    # the simulator node whose parameters are set
    lead_s: 0.5           # seconds from sending a trajectory to its start
    timeout_s: 10.0       # seconds to wait for the simulator
    home_tolerance: 0.05  # largest joint error from HOME to start a demo
