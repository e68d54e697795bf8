//! ROS 2 bags: MCAP files (rosbag2's default storage since ROS 2 Iron) read linearly in
//! bounded memory ([`reader`]), the CDR decoding of `sensor_msgs/msg/JointState` and
//! `geometry_msgs/msg/PoseStamped` ([`cdr`]), and the rules that make a data set's rows of
//! them ([`import`]). Pure: no runtime, no service; `mantra dataset import` (src/cli/bag.rs)
//! streams the rows to the server. See docs/rosbag.md.

pub mod cdr;
pub mod import;
pub mod reader;
