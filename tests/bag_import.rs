//! `mantra dataset import` as a user runs it: MCAP files written here with the `mcap`
//! crate's writer (and a CDR encoder written here, apart from the one in src/rosbag), the
//! release binary against a real server on a temporary SQLite file, and the stored data set
//! downloaded and compared to the bit.

mod common;

use common::{TestApp, json_of, mantra, spawn_app};
use mantra::codec::decode_f64s;
use mantra::proto;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

/// `dataset import BAG --name NAME <extra> --server URL`.
async fn import(app: &TestApp, bag: &Path, extra: &[&str]) -> Output {
    let mut v: Vec<String> = ["dataset", "import", bag.to_str().unwrap(), "--name", "bag"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    v.extend(extra.iter().map(|s| s.to_string()));
    v.extend(["--server".to_string(), app.url.clone()]);
    mantra(v).await
}

/// One JointState message.
#[derive(Clone)]
struct Js {
    sec: i32,
    nanosec: u32,
    names: Vec<String>,
    p: Vec<f64>,
    v: Vec<f64>,
    e: Vec<f64>,
}

impl Js {
    fn ns(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// Little-endian CDR with the XCDR1 alignment rules (relative to the end of the 4-byte
/// encapsulation header).
struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Self {
        Cdr(vec![0, 1, 0, 0])
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend(v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        self.0.extend(v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.0.extend(s.as_bytes());
        self.0.push(0);
    }
    fn f64s(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        for &x in v {
            self.f64(x);
        }
    }
}

fn joint_state_cdr(m: &Js) -> Vec<u8> {
    let mut c = Cdr::new();
    c.u32(m.sec as u32);
    c.u32(m.nanosec);
    c.string("base");
    c.u32(m.names.len() as u32);
    for n in &m.names {
        c.string(n);
    }
    c.f64s(&m.p);
    c.f64s(&m.v);
    c.f64s(&m.e);
    c.0
}

fn pose_cdr(ns: i64, p: [f64; 3]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.u32((ns.div_euclid(1_000_000_000)) as i32 as u32);
    c.u32(ns.rem_euclid(1_000_000_000) as u32);
    c.string("world");
    for v in p.into_iter().chain([0.0, 0.0, 0.0, 1.0]) {
        c.f64(v);
    }
    c.0
}

struct Topic {
    name: &'static str,
    schema: &'static str,
    encoding: &'static str,
    /// (log time ns, CDR bytes)
    messages: Vec<(u64, Vec<u8>)>,
}

fn joint_topic(messages: &[Js]) -> Topic {
    Topic {
        name: "/joint_states",
        schema: "sensor_msgs/msg/JointState",
        encoding: "cdr",
        messages: messages
            .iter()
            .map(|m| (m.ns() as u64, joint_state_cdr(m)))
            .collect(),
    }
}

/// Writes the topics' messages in log-time order, zstd chunks of `chunk_size` bytes.
fn write_bag(path: &Path, topics: &[Topic], chunk_size: u64) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(chunk_size))
        .profile("ros2")
        .create(file)
        .unwrap();
    let mut all = Vec::new();
    for topic in topics {
        let schema = w.add_schema(topic.schema, "ros2msg", b"").unwrap();
        let channel = w
            .add_channel(schema, topic.name, topic.encoding, &BTreeMap::new())
            .unwrap();
        for (t, data) in &topic.messages {
            all.push((*t, channel, data.clone()));
        }
    }
    all.sort_by_key(|m| m.0);
    for (i, (t, channel, data)) in all.iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: *channel,
            sequence: i as u32,
            log_time: *t,
            publish_time: *t,
        };
        w.write_to_known_channel(&header, data).unwrap();
    }
    w.finish().unwrap();
}

/// Deterministic values that exercise the bits: irrational-looking fractions, a subnormal,
/// negative zero and large magnitudes.
fn value(i: usize, j: usize, field: usize) -> f64 {
    let base = ((i * 7919 + j * 104_729 + field * 1_299_709) % 1_000_003) as f64;
    match (i + j + field) % 11 {
        0 => -0.0,
        1 => 5e-324 * (1 + j) as f64,
        2 => base * 1e300,
        _ => (base / 1_000_003.0 - 0.5) * std::f64::consts::PI,
    }
}

fn names(list: &[&str]) -> Vec<String> {
    list.iter().map(|s| s.to_string()).collect()
}

/// Messages at irregular stamps from 1.7e9 s on, one of them across a second boundary.
fn messages(count: usize, joints: &[&str], fields: [bool; 3]) -> Vec<Js> {
    let t0: i64 = 1_700_000_000 * 1_000_000_000 + 999_000_000;
    (0..count)
        .map(|i| {
            let ns = t0 + (i as i64) * 10_000_000 + (i as i64 % 7) * 13;
            let field = |k: usize| -> Vec<f64> {
                if fields[k] {
                    (0..joints.len()).map(|j| value(i, j, k)).collect()
                } else {
                    Vec::new()
                }
            };
            Js {
                sec: (ns / 1_000_000_000) as i32,
                nanosec: (ns % 1_000_000_000) as u32,
                names: names(joints),
                p: field(0),
                v: field(1),
                e: field(2),
            }
        })
        .collect()
}

async fn download(app: &TestApp, id: &str) -> (Vec<String>, Vec<f64>) {
    let mut client = app.datasets().await;
    let mut stream = client
        .download(proto::DownloadDatasetRequest { id: id.into() })
        .await
        .unwrap()
        .into_inner();
    let mut names = Vec::new();
    let mut values = Vec::new();
    while let Some(m) = stream.message().await.unwrap() {
        if let Some(info) = m.info {
            names = info.columns.iter().map(|c| c.name.clone()).collect();
        }
        values.extend(decode_f64s(&m.data).unwrap());
    }
    (names, values)
}

async fn dataset_count(app: &TestApp) -> usize {
    let mut client = app.datasets().await;
    client
        .list(proto::ListDatasetsRequest {
            page_size: 100,
            page_token: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .datasets
        .len()
}

fn t_of(m: &Js, first: &Js) -> f64 {
    (m.ns() - first.ns()) as f64 / 1e9
}

fn bits(values: &[f64]) -> Vec<u64> {
    values.iter().map(|v| v.to_bits()).collect()
}

fn bag_path(app: &TestApp, name: &str) -> PathBuf {
    app.dir().join(name)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bag_imports_to_the_bit_in_the_order_of_the_names_and_by_name_when_reordered() {
    let app = spawn_app().await;
    let joints = ["shoulder", "elbow", "wrist"];
    let mut msgs = messages(2500, &joints, [true, true, true]);
    // From message 100 on, the driver lists the joints in another order.
    for m in &mut msgs[100..] {
        let order = [2, 0, 1];
        m.names = order.iter().map(|&k| joints[k].to_string()).collect();
        for field in [&mut m.p, &mut m.v, &mut m.e] {
            let old = field.clone();
            *field = order.iter().map(|&k| old[k]).collect();
        }
    }
    let other = Topic {
        name: "/tf",
        schema: "tf2_msgs/msg/TFMessage",
        encoding: "cdr",
        messages: (0..50).map(|i| (i * 1000, vec![0, 1, 0, 0])).collect(),
    };
    let path = bag_path(&app, "arm.mcap");
    // Small chunks: the file has many, and the upload has several blocks.
    write_bag(&path, &[joint_topic(&msgs), other], 16 << 10);

    let out = json_of(&import(&app, &path, &["--robot", "arm", "--json"]).await);
    assert_eq!(out["rows"], 2500);
    assert_eq!(out["cols"], 10);
    assert_eq!(out["robot"], "arm");
    assert_eq!(out["import"]["messages"], 2500);
    assert_eq!(out["import"]["joints"], serde_json::json!(joints));
    assert_eq!(out["import"]["start_stamp"]["sec"], 1_700_000_000);
    assert_eq!(out["import"]["start_stamp"]["nanosec"], 999_000_000);
    assert_eq!(out["import"]["start_stamp_ns"], msgs[0].ns());
    let (names, values) = download(&app, out["id"].as_str().unwrap()).await;
    assert_eq!(
        names,
        [
            "t", "q1", "q2", "q3", "dq1", "dq2", "dq3", "tau1", "tau2", "tau3"
        ]
    );
    let mut expected = Vec::new();
    for (i, m) in msgs.iter().enumerate() {
        expected.push(t_of(m, &msgs[0]));
        // Joint j of the columns is `joints[j]`; from message 100 its value is at the index
        // of that name in the message.
        for field in 0..3 {
            for j in 0..3 {
                expected.push(value(i, j, field));
            }
        }
    }
    assert_eq!(bits(&values), bits(&expected));
    // The time column from integer nanoseconds: message 1 is 10 ms and 13 ns later.
    assert_eq!(values[10], 0.010000013);

    // --joints picks and orders.
    let out = json_of(&import(&app, &path, &["--joints", "wrist,shoulder", "--json"]).await);
    assert_eq!(
        out["import"]["joints"],
        serde_json::json!(["wrist", "shoulder"])
    );
    let (names, values) = download(&app, out["id"].as_str().unwrap()).await;
    assert_eq!(names, ["t", "q1", "q2", "dq1", "dq2", "tau1", "tau2"]);
    for (i, row) in values.chunks(7).enumerate() {
        let want: Vec<f64> = [(0, 2), (0, 0), (1, 2), (1, 0), (2, 2), (2, 0)]
            .iter()
            .map(|&(field, j)| value(i, j, field))
            .collect();
        assert_eq!(bits(&row[1..]), bits(&want), "row {i}");
    }

    // The human output names the start stamp and the mean rate.
    let out = import(&app, &path, &[]).await;
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("start stamp: 1700000000.999000000 s (t = 0)"),
        "{text}"
    );
    assert!(text.contains("mean rate:"), "{text}");
    assert_eq!(dataset_count(&app).await, 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn derive_adds_velocities_and_accelerations_to_a_bag_without_them() {
    let app = spawn_app().await;
    let msgs: Vec<Js> = (0..400)
        .map(|i| {
            let ns = 5_000_000_000i64 + i * 5_000_000; // 200 Hz
            let t = (ns - 5_000_000_000) as f64 / 1e9;
            Js {
                sec: (ns / 1_000_000_000) as i32,
                nanosec: (ns % 1_000_000_000) as u32,
                names: names(&["a", "b"]),
                p: vec![t.sin(), (2.0 * t).cos()],
                v: Vec::new(),
                e: vec![1.0, -1.0],
            }
        })
        .collect();
    let path = bag_path(&app, "nov.mcap");
    write_bag(&path, &[joint_topic(&msgs)], 1 << 20);
    let out = json_of(&import(&app, &path, &["--derive", "--smoothing", "none", "--json"]).await);
    assert_eq!(out["name"], "bag");
    let derived = out["import"]["derive"]["columns"].as_array().unwrap();
    assert_eq!(derived.len(), 2);
    assert_eq!(derived[0]["velocity_column"], "dq1");
    assert_eq!(
        dataset_count(&app).await,
        1,
        "only the derived data set remains"
    );
    let (names, values) = download(&app, out["id"].as_str().unwrap()).await;
    assert_eq!(
        names,
        [
            "t", "q1", "q2", "tau1", "tau2", "dq1", "dq2", "ddq1", "ddq2"
        ]
    );
    let mut worst = 0.0f64;
    for (i, row) in values.chunks(9).enumerate() {
        let t = row[0];
        assert_eq!(row[1].to_bits(), msgs[i].p[0].to_bits(), "positions kept");
        assert_eq!(row[2].to_bits(), msgs[i].p[1].to_bits());
        if (10..390).contains(&i) {
            worst = worst
                .max((row[5] - t.cos()).abs())
                .max((row[6] + 2.0 * (2.0 * t).sin()).abs())
                .max((row[7] + t.sin()).abs());
        }
    }
    assert!(worst < 1e-4, "derivatives off by {worst}");

    // A bag with velocities: --derive is refused before anything is stored.
    let with_v = messages(10, &["a"], [true, true, false]);
    let path = bag_path(&app, "v.mcap");
    write_bag(&path, &[joint_topic(&with_v)], 1 << 20);
    let out = import(&app, &path, &["--derive"]).await;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--derive: /joint_states records velocities"),
        "{stderr}"
    );
    // Derive refuses 3 rows (it needs 4): nothing stays.
    let short = messages(3, &["a"], [true, false, false]);
    let path = bag_path(&app, "short.mcap");
    write_bag(&path, &[joint_topic(&short)], 1 << 20);
    let out = import(&app, &path, &["--derive"]).await;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("nothing is stored"), "{stderr}");
    assert_eq!(dataset_count(&app).await, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_end_effector_topic_is_interpolated_onto_the_joint_stamps() {
    let app = spawn_app().await;
    let msgs = messages(300, &["a", "b"], [true, false, true]);
    // Poses every 25 ms from message 20's stamp to message 250's.
    let first = msgs[20].ns();
    let last = msgs[250].ns();
    let mut poses = Vec::new();
    let mut ns = first;
    while ns < last {
        poses.push(ns);
        ns += 25_000_000;
    }
    poses.push(last);
    let pose_at = |k: usize| -> [f64; 3] {
        let k = k as f64;
        [k.sqrt(), -k / 7.0, 1.0 + 1.0 / (k + 3.0)]
    };
    let ee = Topic {
        name: "/ee_pose",
        schema: "geometry_msgs/msg/PoseStamped",
        encoding: "cdr",
        messages: poses
            .iter()
            .enumerate()
            .map(|(k, &ns)| (ns as u64, pose_cdr(ns, pose_at(k))))
            .collect(),
    };
    let path = bag_path(&app, "ee.mcap");
    write_bag(&path, &[joint_topic(&msgs), ee], 8 << 10);
    let out = json_of(&import(&app, &path, &["--ee-topic", "/ee_pose", "--json"]).await);
    let e = &out["import"]["end_effector"];
    assert_eq!(e["messages"], poses.len());
    assert_eq!(e["dropped_before"], 20);
    assert_eq!(e["dropped_after"], 49);
    assert_eq!(out["rows"], 231);
    assert_eq!(out["import"]["start_stamp_ns"], msgs[20].ns());
    let (names, values) = download(&app, out["id"].as_str().unwrap()).await;
    assert_eq!(names, ["t", "q1", "q2", "tau1", "tau2", "x", "y", "z"]);
    for (r, row) in values.chunks(8).enumerate() {
        let m = &msgs[20 + r];
        let t = m.ns();
        let k = poses.partition_point(|&p| p <= t) - 1;
        let want: [f64; 3] = if poses[k] == t {
            pose_at(k)
        } else {
            let (a, b) = (poses[k], poses[k + 1]);
            let w = (t - a) as f64 / (b - a) as f64;
            let (pa, pb) = (pose_at(k), pose_at(k + 1));
            [0, 1, 2].map(|c| pa[c] + w * (pb[c] - pa[c]))
        };
        assert_eq!(row[0].to_bits(), t_of(m, &msgs[20]).to_bits(), "row {r}");
        assert_eq!(bits(&row[5..]), bits(&want), "row {r}");
        assert_eq!(row[1].to_bits(), m.p[0].to_bits());
    }

    // Poses that go back in time are refused.
    let mut ee = Topic {
        name: "/ee_pose",
        schema: "geometry_msgs/msg/PoseStamped",
        encoding: "cdr",
        messages: vec![],
    };
    for (k, ns) in [first, first + 10, first + 5].into_iter().enumerate() {
        ee.messages.push((k as u64, pose_cdr(ns, [0.0; 3])));
    }
    let path = bag_path(&app, "back.mcap");
    write_bag(&path, &[joint_topic(&msgs), ee], 8 << 10);
    let out = import(&app, &path, &["--ee-topic", "/ee_pose"]).await;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("/ee_pose pose message 2: header.stamp"),
        "{stderr}"
    );
    assert!(stderr.contains("the pose stamps must increase"), "{stderr}");
    assert_eq!(dataset_count(&app).await, 1);
}

/// Each refusal names the message and the reason, and nothing is stored.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_refusal_names_the_message_and_stores_nothing() {
    let app = spawn_app().await;
    let good = messages(3000, &["a", "b"], [true, true, false]);
    let cases: Vec<(&str, Vec<Topic>, Vec<&str>, &str)> = vec![
        (
            "length",
            vec![joint_topic(&{
                let mut m = good.clone();
                m[2000].v.pop();
                m
            })],
            vec![],
            "/joint_states message 2000: velocity has 1 values for 2 joint names (it must have 0 or 2)",
        ),
        (
            "missing",
            vec![joint_topic(&{
                let mut m = good.clone();
                m[7].v.clear();
                m
            })],
            vec![],
            "/joint_states message 7: velocity is empty, but message 0 has velocity values",
        ),
        (
            "appears",
            vec![joint_topic(&{
                let mut m = good.clone();
                m[9].e = vec![1.0, 2.0];
                m
            })],
            vec![],
            "/joint_states message 9: effort has values, but message 0 has none",
        ),
        (
            "names",
            vec![joint_topic(&{
                let mut m = good.clone();
                m[2999].names = names(&["a", "c"]);
                m
            })],
            vec![],
            "/joint_states message 2999: the joint names changed: message 0 names ['a', 'b'], this one ['a', 'c']",
        ),
        (
            "unknown joint",
            vec![joint_topic(&good)],
            vec!["--joints", "a,zz"],
            "--joints: the bag has no joint 'zz'; message 0 names ['a', 'b']",
        ),
        (
            "absent",
            vec![
                joint_topic(&good),
                Topic {
                    name: "/ee",
                    schema: "geometry_msgs/msg/PoseStamped",
                    encoding: "cdr",
                    messages: vec![],
                },
            ],
            vec!["--topic", "/joints"],
            "the bag has no topic /joints; its topics: /ee (geometry_msgs/msg/PoseStamped), /joint_states (sensor_msgs/msg/JointState)",
        ),
        (
            "schema",
            vec![Topic {
                name: "/joint_states",
                schema: "std_msgs/msg/String",
                encoding: "cdr",
                messages: vec![(1, vec![0, 1, 0, 0, 1, 0, 0, 0, 0])],
            }],
            vec![],
            "topic /joint_states has schema 'std_msgs/msg/String', not sensor_msgs/msg/JointState",
        ),
        (
            "encoding",
            vec![Topic {
                name: "/joint_states",
                schema: "sensor_msgs/msg/JointState",
                encoding: "json",
                messages: vec![(1, b"{}".to_vec())],
            }],
            vec![],
            "topic /joint_states has message encoding 'json', not cdr",
        ),
        (
            "empty",
            vec![Topic {
                name: "/joint_states",
                schema: "sensor_msgs/msg/JointState",
                encoding: "cdr",
                messages: vec![],
            }],
            vec![],
            "topic /joint_states has no messages",
        ),
        (
            "corrupt message",
            vec![{
                let mut t = joint_topic(&good);
                t.messages[1500].1.truncate(30);
                t
            }],
            vec![],
            "/joint_states message 1500: ",
        ),
        (
            "nan",
            vec![joint_topic(&{
                let mut m = good.clone();
                m[11].p[1] = f64::NAN;
                m
            })],
            vec![],
            "/joint_states message 11: position of joint 'b' is NaN",
        ),
    ];
    for (label, topics, extra, want) in cases {
        let path = bag_path(&app, &format!("{}.mcap", label.replace(' ', "_")));
        write_bag(&path, &topics, 16 << 10);
        let out = import(&app, &path, &extra).await;
        assert!(!out.status.success(), "{label}: succeeded");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(want), "{label}: {stderr}");
        assert_eq!(
            dataset_count(&app).await,
            0,
            "{label}: something was stored"
        );
    }

    // A file cut short: the first chunks are uploaded before the cut is reached, then the
    // upload is abandoned.
    let path = bag_path(&app, "whole.mcap");
    write_bag(&path, &[joint_topic(&good)], 16 << 10);
    let bytes = std::fs::read(&path).unwrap();
    for cut in [bytes.len() * 3 / 4, bytes.len() - 10, 20] {
        let cut_path = bag_path(&app, "cut.mcap");
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        let out = import(&app, &cut_path, &[]).await;
        assert!(!out.status.success(), "cut at {cut}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains("not a readable MCAP file"),
            "cut at {cut}: {stderr}"
        );
        assert_eq!(dataset_count(&app).await, 0, "cut at {cut}");
    }
    app.assert_no_chunks_remain().await;
}
