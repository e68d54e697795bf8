//! `mantra dataset import`: one topic of `sensor_msgs/msg/JointState` messages in a ROS 2
//! bag (MCAP, CDR) becomes one data set, streamed through the ordinary upload while the
//! file is read, so memory does not grow with the bag. The rules (columns, time, refusals)
//! are in [`crate::rosbag::import`] and docs/rosbag.md; this file reads, streams and prints.

use super::client::{CliError, dataset_client};
use super::files::RowSource;
use super::{ClientOpts, SmoothingArg};
use crate::proto;
use crate::rosbag::cdr::{self, Stamp};
use crate::rosbag::import::{
    JOINT_STATE, JointRows, POSE_STAMPED, PoseAt, PoseTrack, seconds_since,
};
use crate::rosbag::reader::BagReader;
use clap::Args;
use serde_json::{Value, json};
use std::collections::BTreeSet;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// The arguments of `dataset import`.
#[derive(Debug, Args)]
#[command(after_long_help = IMPORT_HELP)]
pub struct ImportArgs {
    /// The MCAP file (rosbag2's .mcap storage; metadata.yaml is not needed). zstd and lz4
    /// chunk compression are read.
    pub bag: PathBuf,
    /// The topic of sensor_msgs/msg/JointState messages (CDR).
    #[arg(long, default_value = "/joint_states")]
    pub topic: String,
    /// Name of the data set.
    #[arg(long)]
    pub name: String,
    /// Robot that recorded it.
    #[arg(long, default_value = "")]
    pub robot: String,
    /// Sample rate in Hz to store (0 = unknown). The import prints the mean rate of the
    /// stamps, (rows − 1) / (t_last − t_first), but does not store it unless given here.
    #[arg(long, default_value_t = 0.0)]
    pub sample_rate: f64,
    /// Joints to import, by name, comma-separated, in column order (default: every joint,
    /// in the order of the first message's names).
    #[arg(long, value_delimiter = ',', num_args = 1)]
    pub joints: Option<Vec<String>>,
    /// A topic of geometry_msgs/msg/PoseStamped end-effector poses: their positions become
    /// columns x, y, z, interpolated linearly onto the joint stamps (the orientation is not
    /// imported). Joint rows before the first pose stamp or after the last are dropped and
    /// counted. Joint stamps must not decrease, pose stamps must increase.
    #[arg(long)]
    pub ee_topic: Option<String>,
    /// For a bag without velocities: add dq<i> and ddq<i> from the positions with the
    /// server's Derive (a smoothing spline per joint, see `dataset derive`). The recorded
    /// positions are kept as they are. One data set is stored (the import is derived, then
    /// deleted), with the columns t, q<i>, tau<i> (when recorded), then dq<i>, then ddq<i>.
    #[arg(long)]
    pub derive: bool,
    /// With --derive: gcv (the default), none, noise=SIGMA or lambda=L, as for
    /// `dataset derive`.
    #[arg(long, value_parser = SmoothingArg::parse, requires = "derive")]
    pub smoothing: Option<SmoothingArg>,
}

const IMPORT_HELP: &str = "\
Columns: t, then q1..qn from position, dq1..dqn from velocity, tau1..taun from effort (each \
group only if the first message has that field), then x, y, z with --ee-topic. Joint i is \
the i-th of --joints, else of the first message's names; later messages may list the same \
names in another order (values are taken by name).

Time: t is seconds since the header stamp of the data set's first row, computed from integer \
nanoseconds, (ns - ns0) / 1e9, so it is exact to one rounding; the absolute stamp of that row \
is printed (start stamp, and start_stamp in --json).

Refused, naming the message (0-based among the topic's messages) and nothing stored: an \
array whose length is neither 0 nor the number of names; a field empty in one message and \
not in another; a different set of names; a name twice; a non-finite value; --joints naming \
an unknown joint; a topic that is absent (the topics present are listed), of another schema \
or not CDR; a topic without messages; a truncated or corrupt file. See docs/rosbag.md.";

/// What the import saw, filled in by the reader thread while the upload runs.
#[derive(Debug, Default)]
struct Stats {
    messages: usize,
    rows: u64,
    origin: Option<Stamp>,
    last_t: f64,
    poses: usize,
    dropped_before: u64,
    dropped_after: u64,
}

pub async fn run(opts: &ClientOpts, args: ImportArgs) -> Result<(), CliError> {
    let label = args.bag.display().to_string();
    let fail = |reason: String| CliError::local(format!("{label}: {reason}"));
    // A first look at message 0 fixes the columns the upload header announces; the upload
    // then reads the file again from the start (message 0 included) in one pass.
    let rows = {
        let mut joints = TopicStream::open(&args.bag, &args.topic, JOINT_STATE)?;
        let first = match joints.next().map_err(&fail)? {
            Some((_, data)) => cdr::decode_joint_state(data)
                .map_err(|e| fail(format!("{} message 0: {e}", args.topic)))?,
            None => return Err(fail(joints.why_empty())),
        };
        JointRows::new(&first, args.joints.as_deref()).map_err(|e| {
            if e.starts_with("--joints") {
                fail(e)
            } else {
                fail(format!("{} message 0: {e}", args.topic))
            }
        })?
    };
    let layout = rows.layout().clone();
    if args.derive {
        if layout.velocity {
            return Err(fail(format!(
                "--derive: {} records velocities; import without --derive (and run \
                 `dataset derive` on the data set for smoothed ones)",
                args.topic
            )));
        }
        if !layout.position {
            return Err(fail(format!(
                "--derive: {} records no positions to derive from",
                args.topic
            )));
        }
    }
    let rows = if args.ee_topic.is_some() {
        rows.with_end_effector()
    } else {
        rows
    };
    let stats = Arc::new(Mutex::new(Stats::default()));
    let source = BagSource {
        label: label.clone(),
        joints: TopicStream::open(&args.bag, &args.topic, JOINT_STATE)?,
        columns: rows.layout().column_names(),
        rows,
        ee: match &args.ee_topic {
            None => None,
            Some(topic) => Some(EeStream {
                poses: PoseSource {
                    stream: TopicStream::open(&args.bag, topic, POSE_STAMPED)?,
                    last: None,
                },
                track: PoseTrack::new(),
                last_joint: None,
            }),
        },
        values: Vec::new(),
        stats: Arc::clone(&stats),
        ended: false,
    };
    let file_bytes = std::fs::metadata(&args.bag).map(|m| m.len()).unwrap_or(0);
    let imported = super::datasets::upload_source(
        opts,
        Box::new(source),
        args.name.clone(),
        args.robot.clone(),
        args.sample_rate,
        file_bytes,
    )
    .await?;
    let stats = std::mem::take(&mut *stats.lock().unwrap_or_else(|e| e.into_inner()));
    let (info, derived) = if args.derive {
        let (info, columns) = derive(opts, &imported, &args).await?;
        (info, Some(columns))
    } else {
        (imported, None)
    };

    let smoothing = args.smoothing.unwrap_or(SmoothingArg::GCV);
    let origin = stats.origin.unwrap_or(Stamp { sec: 0, nanosec: 0 });
    let mean_rate =
        (stats.rows >= 2 && stats.last_t > 0.0).then(|| (stats.rows - 1) as f64 / stats.last_t);
    if opts.json {
        let mut v = super::datasets::info_json(&info);
        v["import"] = json!({
            "bag": label,
            "topic": args.topic,
            "messages": stats.messages,
            "joints": layout.joints,
            "start_stamp": { "sec": origin.sec, "nanosec": origin.nanosec },
            "start_stamp_ns": origin.nanos(),
            "end_t": stats.last_t,
            "mean_rate_hz": mean_rate,
            "end_effector": args.ee_topic.as_ref().map(|topic| json!({
                "topic": topic,
                "messages": stats.poses,
                "dropped_before": stats.dropped_before,
                "dropped_after": stats.dropped_after,
            })),
            "derive": derived.as_ref().map(|columns| json!({
                "smoothing": smoothing.to_string(),
                "columns": columns,
            })),
        });
        println!("{v}");
    } else {
        super::datasets::print_info(opts, &info);
        println!(
            "imported:    {} messages of {} from {label}; joints {}",
            stats.messages,
            args.topic,
            layout.joints.join(", ")
        );
        println!(
            "start stamp: {origin} (t = 0); t ends at {} s",
            stats.last_t
        );
        if let Some(rate) = mean_rate {
            println!("mean rate:   {rate} Hz from the stamps (stored only with --sample-rate)");
        }
        if let Some(topic) = &args.ee_topic {
            println!(
                "end effector: {} poses of {topic}; {} joint rows before the first pose and {} \
                 after the last were dropped",
                stats.poses, stats.dropped_before, stats.dropped_after
            );
        }
        if let Some(columns) = &derived {
            println!("derived:     smoothing {smoothing}");
            for c in columns {
                println!(
                    "  {} -> {}, {}",
                    c["column"].as_str().unwrap_or(""),
                    c["velocity_column"].as_str().unwrap_or(""),
                    c["acceleration_column"].as_str().unwrap_or("")
                );
            }
        }
    }
    Ok(())
}

/// `--derive`: Derive on the imported data set (every joint-position column, the recorded
/// positions kept) stored under the same name, then the imported data set deleted, so one
/// data set remains either way: the derived one, or on a failure none.
async fn derive(
    opts: &ClientOpts,
    imported: &proto::DatasetInfo,
    args: &ImportArgs,
) -> Result<(proto::DatasetInfo, Vec<Value>), CliError> {
    use crate::linalg::Smoothing;
    use proto::SmoothingMethod as M;
    let smoothing = args.smoothing.unwrap_or(SmoothingArg::GCV);
    let (method, noise_std, smoothing_lambda) = match smoothing.0 {
        None => (M::None, 0.0, 0.0),
        Some(Smoothing::Gcv) => (M::Gcv, 0.0, 0.0),
        Some(Smoothing::NoiseStd(s)) => (M::Noise, s, 0.0),
        Some(Smoothing::Lambda(l)) => (M::Lambda, 0.0, l),
    };
    let mut client = dataset_client(opts).await?;
    let reply = client
        .derive(proto::DeriveRequest {
            id: imported.id.clone(),
            columns: Vec::new(),
            method: method as i32,
            noise_std,
            smoothing_lambda,
            keep_recorded_positions: true,
            drop_other_columns: false,
            name: args.name.clone(),
        })
        .await;
    let deleted = client
        .delete(proto::DeleteDatasetRequest {
            id: imported.id.clone(),
        })
        .await;
    let reply = match (reply, deleted) {
        (Ok(reply), Ok(_)) => reply.into_inner(),
        (Ok(reply), Err(d)) => {
            return Err(CliError::local(format!(
                "--derive stored {}, but the imported data set {} could not be deleted: {}",
                reply.into_inner().dataset.map(|d| d.id).unwrap_or_default(),
                imported.id,
                d.message()
            )));
        }
        (Err(e), Ok(_)) => {
            return Err(CliError {
                code: Some(e.code()),
                message: format!(
                    "--derive: {}; nothing is stored (the imported data set {} was deleted)",
                    e.message(),
                    imported.id
                ),
            });
        }
        (Err(e), Err(d)) => {
            return Err(CliError {
                code: Some(e.code()),
                message: format!(
                    "--derive: {}; the imported data set {} is still stored (deleting it \
                     failed: {})",
                    e.message(),
                    imported.id,
                    d.message()
                ),
            });
        }
    };
    let columns = match super::datasets::derived_json(&reply) {
        Value::Array(columns) => columns,
        _ => Vec::new(),
    };
    let info = reply
        .dataset
        .ok_or_else(|| CliError::local("the server's Derive reply has no data set"))?;
    Ok((info, columns))
}

/// The messages of one topic, in file order, with the topic's schema and encoding checked
/// on the first message of each of its channels.
struct TopicStream {
    reader: BagReader<File>,
    topic: String,
    schema: &'static str,
    /// Channels already checked to be on the topic with the right schema and encoding.
    checked: BTreeSet<u16>,
    /// Messages of the topic so far.
    count: usize,
}

impl TopicStream {
    fn open(path: &Path, topic: &str, schema: &'static str) -> Result<Self, CliError> {
        let file = File::open(path)
            .map_err(|e| CliError::local(format!("cannot open {}: {e}", path.display())))?;
        Ok(TopicStream {
            reader: BagReader::new(file),
            topic: topic.to_owned(),
            schema,
            checked: BTreeSet::new(),
            count: 0,
        })
    }

    /// The next message of the topic and its index among them; the error is the reason.
    fn next(&mut self) -> Result<Option<(usize, &[u8])>, String> {
        loop {
            let Some(m) = self.reader.next_message().map_err(|e| e.to_string())? else {
                return Ok(None);
            };
            let channel_id = m.channel_id;
            if !self.checked.contains(&channel_id) {
                let channel = &self.reader.channels()[&channel_id];
                if channel.topic != self.topic {
                    continue;
                }
                check_channel(&self.topic, self.schema, channel)?;
                self.checked.insert(channel_id);
            }
            break;
        }
        let index = self.count;
        self.count += 1;
        // The loop above ended on a message of the topic; the reader still holds it.
        Ok(Some((index, self.reader.current())))
    }

    /// Why the topic gave no message, after the whole file was read.
    fn why_empty(&self) -> String {
        let channels = self.reader.channels();
        if let Some(c) = channels.values().find(|c| c.topic == self.topic) {
            if let Err(e) = check_channel(&self.topic, self.schema, c) {
                return e;
            }
            return format!("topic {} has no messages", self.topic);
        }
        let present: Vec<String> = channels
            .values()
            .map(|c| {
                let schema = if c.schema_name.is_empty() {
                    "no schema"
                } else {
                    &c.schema_name
                };
                format!("{} ({schema})", c.topic)
            })
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        if present.is_empty() {
            format!(
                "the bag has no topic {}; it has no topics at all",
                self.topic
            )
        } else {
            format!(
                "the bag has no topic {}; its topics: {}",
                self.topic,
                present.join(", ")
            )
        }
    }
}

fn check_channel(
    topic: &str,
    schema: &str,
    channel: &crate::rosbag::reader::ChannelInfo,
) -> Result<(), String> {
    if channel.schema_name != schema {
        return Err(format!(
            "topic {topic} has schema '{}', not {schema}",
            channel.schema_name
        ));
    }
    if channel.message_encoding != "cdr" {
        return Err(format!(
            "topic {topic} has message encoding '{}', not cdr",
            channel.message_encoding
        ));
    }
    Ok(())
}

/// The end-effector topic's positions, pulled in stamp order.
struct PoseSource {
    stream: TopicStream,
    last: Option<Stamp>,
}

impl PoseSource {
    fn pull(&mut self) -> Result<Option<(i64, [f64; 3])>, String> {
        let topic = self.stream.topic.clone();
        let Some((index, data)) = self.stream.next()? else {
            if self.stream.count == 0 {
                return Err(format!("--ee-topic: {}", self.stream.why_empty()));
            }
            return Ok(None);
        };
        let at = |reason: String| format!("{topic} pose message {index}: {reason}");
        let pose = cdr::decode_pose_stamped(data).map_err(|e| at(e.to_string()))?;
        check_nanosec(pose.stamp).map_err(at)?;
        if let Some(last) = self.last
            && pose.stamp <= last
        {
            return Err(at(format!(
                "header.stamp {} is not after the previous pose's {last}; the pose stamps must \
                 increase",
                pose.stamp
            )));
        }
        for (v, axis) in pose.position.iter().zip(["x", "y", "z"]) {
            if !v.is_finite() {
                return Err(at(format!("pose.position.{axis} is {v}")));
            }
        }
        self.last = Some(pose.stamp);
        Ok(Some((pose.stamp.nanos(), pose.position)))
    }
}

struct EeStream {
    poses: PoseSource,
    track: PoseTrack,
    last_joint: Option<Stamp>,
}

fn check_nanosec(stamp: Stamp) -> Result<(), String> {
    if stamp.nanosec >= 1_000_000_000 {
        return Err(format!(
            "header.stamp.nanosec {} is not below 1e9",
            stamp.nanosec
        ));
    }
    Ok(())
}

/// The rows of the import, read as the upload asks for them.
struct BagSource {
    label: String,
    joints: TopicStream,
    rows: JointRows,
    columns: Vec<String>,
    ee: Option<EeStream>,
    /// One message's joint values.
    values: Vec<f64>,
    stats: Arc<Mutex<Stats>>,
    ended: bool,
}

impl BagSource {
    fn fail(&self, reason: String) -> CliError {
        CliError::local(format!("{}: {reason}", self.label))
    }

    /// Appends the row of the next message, if it is kept; `Ok(None)` at the end.
    fn next_row(&mut self, out: &mut Vec<f64>) -> Result<Option<bool>, String> {
        let topic = self.joints.topic.clone();
        let Some((index, data)) = self.joints.next()? else {
            return Ok(None);
        };
        let at = |reason: String| format!("{topic} message {index}: {reason}");
        let m = cdr::decode_joint_state(data).map_err(|e| at(e.to_string()))?;
        check_nanosec(m.stamp).map_err(at)?;
        self.values.clear();
        self.rows.push_values(&m, &mut self.values).map_err(at)?;
        let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        stats.messages += 1;
        let pose = match &mut self.ee {
            None => None,
            Some(ee) => {
                if let Some(last) = ee.last_joint
                    && m.stamp < last
                {
                    return Err(at(format!(
                        "header.stamp {} is before the previous message's {last}; with \
                         --ee-topic the joint stamps must not decrease",
                        m.stamp
                    )));
                }
                ee.last_joint = Some(m.stamp);
                let poses = &mut ee.poses;
                let place = ee.track.at(m.stamp.nanos(), || poses.pull())?;
                stats.poses = poses.stream.count;
                match place {
                    PoseAt::Before => {
                        stats.dropped_before += 1;
                        return Ok(Some(false));
                    }
                    PoseAt::After => {
                        stats.dropped_after += 1;
                        return Ok(Some(false));
                    }
                    PoseAt::Inside(p) => {
                        if let Some((axis, v)) =
                            ["x", "y", "z"].iter().zip(p).find(|(_, v)| !v.is_finite())
                        {
                            return Err(at(format!("the interpolated end-effector {axis} is {v}")));
                        }
                        Some(p)
                    }
                }
            }
        };
        let origin = *stats.origin.get_or_insert(m.stamp);
        let t = seconds_since(origin, m.stamp);
        stats.last_t = t;
        stats.rows += 1;
        out.push(t);
        out.extend_from_slice(&self.values);
        if let Some(p) = pose {
            out.extend_from_slice(&p);
        }
        Ok(Some(true))
    }

    /// At the end of the joint topic: the pose topic is read to its end (so every pose is
    /// checked and counted), and an import without rows is refused.
    fn finish(&mut self) -> Result<(), String> {
        let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        if stats.messages == 0 {
            return Err(self.joints.why_empty());
        }
        if let Some(ee) = &mut self.ee {
            while ee.poses.pull()?.is_some() {}
            stats.poses = ee.poses.stream.count;
            if stats.rows == 0 {
                return Err(format!(
                    "no joint stamp lies within the time range of the {} poses of {} \
                     ({} rows before it, {} after)",
                    stats.poses, ee.poses.stream.topic, stats.dropped_before, stats.dropped_after
                ));
            }
        }
        Ok(())
    }
}

impl RowSource for BagSource {
    fn column_names(&self) -> &[String] {
        &self.columns
    }

    fn read_rows(&mut self, max_rows: usize, out: &mut Vec<f64>) -> Result<usize, CliError> {
        let mut rows = 0;
        while rows < max_rows && !self.ended {
            match self.next_row(out) {
                Ok(Some(true)) => rows += 1,
                Ok(Some(false)) => {}
                Ok(None) => {
                    self.ended = true;
                    self.finish().map_err(|e| self.fail(e))?;
                }
                Err(e) => return Err(self.fail(e)),
            }
        }
        Ok(rows)
    }

    fn position(&self) -> u64 {
        self.joints.reader.position()
    }
}
