# player_node: replay a rosbag2 bag onto its topics.
/**:  # any node name, so that __node:= renames keep these values
  ros__parameters:
    bag: ''                # the bag to play (set it: -p bag:=bags/sample)
    rate: 1.0              # 2.0 plays twice as fast
    topics: ['']           # [''] plays every topic
    delay_s: 1.0
    loop: false
    publish_clock: false
    depth: 100
