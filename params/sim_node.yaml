# sim_node: the PyBullet arm in real time (see fep_sim_bridge/sim_node.py).
/**:  # any node name, so that __node:= renames keep these values
  ros__parameters:
    rate: 20.0          # Hz of /joint_states and /camera/image_raw
    seed: 0             # scene seed of the start-up layout and of /sim/reset
    grid: train         # train (10x10 grid) or test (8x8 grid) object positions
    task: ''            # sentence the scene is laid out for; '' = the five cubes only
    render: true        # publish camera images
    frame_id: camera    # frame_id of the images
