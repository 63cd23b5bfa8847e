# describer_node: describe the last behaviour with a sentence.
/**:  # any node name, so that __node:= renames keep these values
  ros__parameters:
    checkpoint: ''          # empty: the checkpoint shipped in the package (inference.default_checkpoint)
    method: compare         # compare: the sentence whose plan explains the window best; pb: eq. 30 PB fit
    iterations: 50          # inference iterations per description (method pb)
    samples: 5              # stochastic samples per iteration, one batch (method pb)
    device: auto            # auto, cpu, cuda, cuda:N
    seed: 0
    triggers: [episode, trajectory, request]
    buffer_messages: 600    # 30 s of camera frames and joint states at 20 Hz
    queue_size: 4           # descriptions waiting while one runs; more are rejected
    settle_s: 0.3           # after a trajectory's end, before it is described
    max_edge_gap_s: 0.25    # a window needs messages this close to its start and end
    image_topic: /camera/image_raw
    joint_topic: /joint_states
    episode_topic: /task/episode
    command_topic: /arm_controller/joint_trajectory
    request_topic: /describer/request   # std_msgs/Empty: describe the last (T - 1) * dt s
    sentence_topic: /describer/sentence
    status_topic: /describer/status
