# player_node: replay a rosbag2 bag onto its topics.
/**:  # any node name, so that __node:= renames keep these values
  ros__parameters:
    bag: ''                # the bag to play (set it: -p bag:=bags/sample)
    rate: 1.0              # 2.0 plays twice as fast
    topics: ['']           # [''] plays every topic
    wait_s: 10.0           # at most this long for a subscriber on every played topic
    delay_s: 0.2           # then this much more before the first message
    loop: false
    publish_clock: false
    depth: 100
