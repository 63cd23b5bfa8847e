# planner_node: plan a joint trajectory and imagined frames from a goal sentence.
/**:  # any node name, so that __node:= renames keep these values
  ros__parameters:
    checkpoint: ''          # empty: the checkpoint shipped in the package (inference.default_checkpoint)
    execute: true           # also send each plan to /arm_controller/joint_trajectory
    iterations: 50          # planning iterations per goal
    samples: 5              # stochastic samples per iteration, one batch
    lr: 0.1                 # Adam step size of A and PB (0.03: lower L^g, 4x the iterations)
    patience: 3             # stop a goal after 3 iterations without improvement; 0: all
    device: auto            # auto, cpu, cuda, cuda:N
    seed: 0
    queue_size: 4           # goals waiting while one is planned; more are rejected
    replan_hz: 0.0          # replan from the observed past while executing (Hz); 0: blind
    replan_iterations: 3    # iterations of one replanning cycle
    replan_past: errors     # the observed past enters as prediction errors (or: inputs)
    progress_every: 5       # a progress status every N iterations
    settle_s: 0.3           # after a plan's execution, before the next observation
    max_age_s: 1.0          # older observations count as silent
    observation_timeout_s: 3.0
    goal_topic: /goal
    action_name: /planner/plan_sentence
    image_topic: /camera/image_raw
    joint_topic: /joint_states
    trajectory_topic: /planner/joint_trajectory
    imagined_topic: /planner/imagined/image_raw
    status_topic: /planner/status
    command_topic: /arm_controller/joint_trajectory
