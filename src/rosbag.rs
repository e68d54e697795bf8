//! ROS 2 bags (MCAP files): the CDR decoding of the messages mantra imports. (Being written.)
