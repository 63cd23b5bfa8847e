# recorder_node: record topics into a rosbag2 bag (MCAP, zstd chunks).
/**:  # any node name, so that __node:= renames keep these values
  ros__parameters:
    bag: ''                # empty: bags/rosbag2_YYYY_MM_DD-HH_MM_SS
    topics: ['/joint_states', '/camera/image_raw', '/task/episode', '/sim/scene']
    flush_s: 0.5           # at most this much is lost if the recorder crashes
    chunk_bytes: 1048576
    compress: true
    discovery_s: 0.1
    depth: 100
