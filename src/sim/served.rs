//! Task-space control with a *learned* forward-kinematics model served by mantra: the
//! controller's kinematics (the GP's mean and its Jacobian) come from a `ModelService.Learn`
//! stream, while dynamics, limits and the recorded end effector stay the true chain's
//! (DESIGN §4, "a second controller does the same with a learned forward-kinematics model").
//!
//! # One message per control tick
//!
//! Each control tick sends one `LearnRequest` and waits for its answer:
//!
//! * the **sample** of the tick, the measured `(q, x)` the recorder shows the model through
//!   [`ForwardModel::observe`] (with learning on; the server learns it first), and
//! * the **query**: the posture the controller asks about, with `jacobian = true`.
//!
//! The task-space controller asks `position(q)` then `jacobian(q)` at the same posture, and
//! each tick asks about the posture it will command next (see
//! [`TaskSpaceController`](crate::robot::TaskSpaceController)); the answer is cached by `q`,
//! so both calls cost one round trip. The very first posture (the start posture) is asked
//! once before the simulation starts, in the stream's opening message; that message is not a
//! tick and is not timed. A tick whose posture was already answered sends its sample with the
//! next message instead (or alone, if the next tick's sample is due first), and the last
//! sample is sent alone at the end, so with learning on every recorded row is learned exactly
//! once and the model's version grows by the number of rows.
//!
//! # Bridging sync and async
//!
//! The robot core is synchronous and calls the model through `&self`. The simulation runs on
//! a blocking thread ([`tokio::task::spawn_blocking`]); the model sends requests into the
//! stream with `blocking_send` and waits for answers with `blocking_recv` on a channel that an
//! async task fills from the response stream. Nothing blocks the runtime.
//!
//! A failure of the stream mid-simulation turns the model's answers into NaN, which stops the
//! controller; the stream's own error is then what [`record_with_served_model`] returns.

use crate::codec::{decode_f64s, encode_f64s};
use crate::proto::{self, model_service_client::ModelServiceClient};
use crate::robot::{self, Chain, ForwardModel, RecordConfig, Recording, RobotError, Task};
use crate::transport::ClientChannel;
use crate::transport::MAX_MESSAGE_BYTES;
use std::cell::{Cell, RefCell};
use std::fmt;
use std::time::Instant;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;

/// Round trips of a served-model recording.
#[derive(Clone, Debug, PartialEq)]
pub struct LearnStats {
    /// Timed round trips (one per control tick; the opening message is not counted).
    pub ticks: u64,
    /// Median round-trip latency (µs, nearest rank).
    pub p50_us: f64,
    /// 99th-percentile round-trip latency (µs, nearest rank).
    pub p99_us: f64,
    /// Slowest round trip (µs).
    pub max_us: f64,
    /// Samples the server learned from the stream.
    pub learned: u64,
    /// The model's version when the stream opened.
    pub initial_version: u64,
    /// The model's version after the last message (persisted when the stream closed).
    pub final_version: u64,
}

/// Why a served-model recording failed.
#[derive(Debug)]
pub enum ServedError {
    /// The server refused a call.
    Status(Status),
    /// The model does not fit the arm (wrong input or output columns).
    Model(String),
    /// The stream ended early or answered something malformed.
    Stream(String),
    /// The simulation itself failed.
    Robot(RobotError),
}

impl fmt::Display for ServedError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ServedError::Status(s) => {
                write!(f, "the server refused: {:?}: {}", s.code(), s.message())
            }
            ServedError::Model(m) | ServedError::Stream(m) => f.write_str(m),
            ServedError::Robot(e) => write!(f, "simulation failed: {e}"),
        }
    }
}

impl std::error::Error for ServedError {}

impl From<Status> for ServedError {
    fn from(s: Status) -> Self {
        ServedError::Status(s)
    }
}

/// The input columns a forward-kinematics model of an n-joint arm must take.
pub fn joint_columns(n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("q{i}")).collect()
}

/// Checks that `info` maps exactly `q1..qn` to `x, y, z`, in that order.
pub fn check_model_columns(info: &proto::ModelInfo, n: usize) -> Result<(), ServedError> {
    let names = |cols: &[proto::Column]| cols.iter().map(|c| c.name.clone()).collect::<Vec<_>>();
    let (inputs, outputs) = (names(&info.inputs), names(&info.outputs));
    let want_in = joint_columns(n);
    let want_out = ["x", "y", "z"].map(String::from).to_vec();
    if inputs != want_in || outputs != want_out {
        return Err(ServedError::Model(format!(
            "model {} maps {} -> {}; the controller of this {n}-joint arm needs inputs {} \
             and outputs {}",
            info.id,
            inputs.join(","),
            outputs.join(","),
            want_in.join(","),
            want_out.join(",")
        )));
    }
    Ok(())
}

/// Records `chain` doing `task` with the task-space controller's kinematics from the served
/// model `model_id` over one Learn stream (see the module docs); with `learn`, every tick's
/// measured sample is learned online. Dynamics, limits and the recorded end effector are the
/// chain's. The simulation runs on a blocking thread, `progress` is called there.
pub async fn record_with_served_model(
    channel: ClientChannel,
    model_id: &str,
    chain: &Chain,
    task: &Task,
    cfg: &RecordConfig,
    learn: bool,
    progress: impl FnMut(f64) + Send + 'static,
) -> Result<(Recording, LearnStats), ServedError> {
    let n = chain.dof();
    let mut client = ModelServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let info = client
        .get(proto::GetModelRequest {
            id: model_id.to_owned(),
        })
        .await?
        .into_inner();
    check_model_columns(&info, n)?;
    let q_start = task
        .joint_start()
        .map_or_else(|| cfg.q_start.clone(), <[f64]>::to_vec);
    if q_start.len() != n {
        return Err(ServedError::Robot(RobotError::Dimension {
            what: "q_start",
            expected: n,
            got: q_start.len(),
        }));
    }

    let (req_tx, req_rx) = mpsc::channel::<proto::LearnRequest>(4);
    // The server answers the call only after the first message: send it before awaiting.
    let mut opening = request(None, Some(&q_start));
    opening.model_id = model_id.to_owned();
    req_tx
        .send(opening)
        .await
        .map_err(|_| ServedError::Stream("the Learn stream closed before it opened".into()))?;
    let mut inbound = client
        .learn(ReceiverStream::new(req_rx))
        .await?
        .into_inner();
    let first = inbound.message().await?.ok_or_else(|| {
        ServedError::Stream("the Learn stream ended before its first answer".into())
    })?;
    let primed = answer_of(&first, &q_start)?;
    let initial_version = first.version;

    let (resp_tx, resp_rx) = mpsc::channel(4);
    let relay = tokio::spawn(async move {
        // Read to the end, even after the simulation stops listening: the stream ends only
        // once the server has persisted the model.
        loop {
            match inbound.message().await {
                Ok(Some(r)) => {
                    let _ = resp_tx.send(Ok(r)).await;
                }
                Ok(None) => return None,
                Err(status) => {
                    let _ = resp_tx.send(Err(status.clone())).await;
                    return Some(status);
                }
            }
        }
    });

    let (chain, task, cfg) = (chain.clone(), task.clone(), cfg.clone());
    let simulated = tokio::task::spawn_blocking(move || {
        let model = ServedModel {
            n,
            learn,
            requests: req_tx,
            responses: RefCell::new(resp_rx),
            cache: RefCell::new(vec![primed]),
            pending: RefCell::new(None),
            latencies_ns: RefCell::new(Vec::new()),
            version: Cell::new(initial_version),
            learned: Cell::new(0),
            failure: RefCell::new(None),
        };
        let result = robot::record_with_model(&chain, &model, &task, &cfg, progress);
        if result.is_ok() {
            model.flush();
        }
        let failure = model.failure.take();
        let stats = model.stats(initial_version);
        // dropping the model closes the request stream: the server persists and ends it
        drop(model);
        (result, failure, stats)
    })
    .await
    .map_err(|e| ServedError::Stream(format!("the simulation thread failed: {e}")))?;
    let (result, failure, stats) = simulated;
    let ended = relay
        .await
        .map_err(|e| ServedError::Stream(format!("the stream reader failed: {e}")))?;
    if let Some(f) = failure {
        return Err(f);
    }
    let recording = result.map_err(ServedError::Robot)?;
    if let Some(status) = ended {
        return Err(ServedError::Status(status));
    }
    Ok((recording, stats))
}

/// One answered posture.
#[derive(Clone, Debug)]
struct Answer {
    q: Vec<f64>,
    x: [f64; 3],
    jacobian: [Vec<f64>; 3],
}

/// A 1×cols matrix, or none for no rows.
fn matrix(row: Option<&[f64]>) -> Option<proto::Matrix> {
    row.map(|r| proto::Matrix {
        rows: 1,
        cols: r.len() as u32,
        data: encode_f64s(r),
    })
}

/// A Learn message with an optional sample and an optional query (with the Jacobian).
fn request(sample: Option<(&[f64], [f64; 3])>, query: Option<&[f64]>) -> proto::LearnRequest {
    proto::LearnRequest {
        inputs: matrix(sample.map(|s| s.0)),
        outputs: matrix(sample.as_ref().map(|s| &s.1[..])),
        query: matrix(query),
        jacobian: query.is_some(),
        ..Default::default()
    }
}

/// The mean and Jacobian of a one-row answer for `q`.
fn answer_of(r: &proto::LearnResponse, q: &[f64]) -> Result<Answer, ServedError> {
    let n = q.len();
    let decode = |m: Option<&proto::Matrix>, what: &str, len: usize| {
        let v = decode_f64s(&m.map(|m| m.data.clone()).unwrap_or_default())
            .map_err(|e| ServedError::Stream(format!("the server's {what}: {e}")))?;
        if v.len() != len {
            return Err(ServedError::Stream(format!(
                "the server answered {} {what} values for one posture, expected {len}",
                v.len()
            )));
        }
        Ok(v)
    };
    let mean = decode(r.mean.as_ref(), "mean", 3)?;
    // entry (0, j·n + d) is ∂mean_j/∂q_d
    let jac = decode(r.jacobian.as_ref(), "jacobian", 3 * n)?;
    Ok(Answer {
        q: q.to_vec(),
        x: [mean[0], mean[1], mean[2]],
        jacobian: std::array::from_fn(|j| jac[j * n..(j + 1) * n].to_vec()),
    })
}

/// The [`ForwardModel`] the controller sees: answers come over the Learn stream.
struct ServedModel {
    n: usize,
    learn: bool,
    requests: mpsc::Sender<proto::LearnRequest>,
    responses: RefCell<mpsc::Receiver<Result<proto::LearnResponse, Status>>>,
    /// The last answers (at most two), by posture.
    cache: RefCell<Vec<Answer>>,
    /// The measured sample not yet sent.
    pending: RefCell<Option<(Vec<f64>, [f64; 3])>>,
    latencies_ns: RefCell<Vec<u64>>,
    version: Cell<u64>,
    learned: Cell<u64>,
    /// The first failure; once set, no more messages are sent.
    failure: RefCell<Option<ServedError>>,
}

impl ServedModel {
    /// One timed round trip carrying the pending sample (with learning on) and `query`.
    fn round_trip(&self, query: Option<&[f64]>) -> Option<proto::LearnResponse> {
        if self.failure.borrow().is_some() {
            return None;
        }
        let sample = self.pending.borrow_mut().take();
        let msg = request(sample.as_ref().map(|(q, x)| (&q[..], *x)), query);
        let started = Instant::now();
        let got = match self.requests.blocking_send(msg) {
            Err(_) => None,
            Ok(()) => self.responses.borrow_mut().blocking_recv(),
        };
        self.latencies_ns
            .borrow_mut()
            .push(started.elapsed().as_nanos() as u64);
        match got {
            Some(Ok(r)) => {
                self.version.set(r.version);
                self.learned.set(self.learned.get() + u64::from(r.learned));
                Some(r)
            }
            Some(Err(status)) => {
                *self.failure.borrow_mut() = Some(ServedError::Status(status));
                None
            }
            None => {
                *self.failure.borrow_mut() = Some(ServedError::Stream(
                    "the Learn stream ended in the middle of the simulation".into(),
                ));
                None
            }
        }
    }

    /// The answer for `q`: cached, or one round trip.
    fn answer(&self, q: &[f64]) -> Option<Answer> {
        if let Some(a) = self.cache.borrow().iter().find(|a| a.q == q) {
            return Some(a.clone());
        }
        let r = self.round_trip(Some(q))?;
        match answer_of(&r, q) {
            Ok(a) => {
                let mut cache = self.cache.borrow_mut();
                if cache.len() >= 2 {
                    cache.remove(0);
                }
                cache.push(a.clone());
                Some(a)
            }
            Err(e) => {
                *self.failure.borrow_mut() = Some(e);
                None
            }
        }
    }

    /// Sends a sample that no query took along.
    fn flush(&self) {
        if self.pending.borrow().is_some() {
            self.round_trip(None);
        }
    }

    fn stats(&self, initial_version: u64) -> LearnStats {
        let mut l = self.latencies_ns.borrow().clone();
        l.sort_unstable();
        let rank = |p: f64| -> f64 {
            if l.is_empty() {
                return f64::NAN;
            }
            let i = ((p * l.len() as f64).ceil() as usize).clamp(1, l.len()) - 1;
            l[i] as f64 / 1e3
        };
        LearnStats {
            ticks: l.len() as u64,
            p50_us: rank(0.5),
            p99_us: rank(0.99),
            max_us: rank(1.0),
            learned: self.learned.get(),
            initial_version,
            final_version: self.version.get(),
        }
    }
}

impl ForwardModel for ServedModel {
    fn dof(&self) -> usize {
        self.n
    }

    fn position(&self, q: &[f64]) -> [f64; 3] {
        self.answer(q).map_or([f64::NAN; 3], |a| a.x)
    }

    fn jacobian(&self, q: &[f64]) -> [Vec<f64>; 3] {
        self.answer(q).map_or_else(
            || std::array::from_fn(|_| vec![f64::NAN; self.n]),
            |a| a.jacobian,
        )
    }

    fn observe(&self, q: &[f64], x: [f64; 3]) {
        if !self.learn {
            return;
        }
        // the previous tick's sample went with no query: send it on its own first
        self.flush();
        *self.pending.borrow_mut() = Some((q.to_vec(), x));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(inputs: &[&str], outputs: &[&str]) -> proto::ModelInfo {
        let cols = |names: &[&str]| {
            names
                .iter()
                .map(|n| proto::Column {
                    name: (*n).into(),
                    ..Default::default()
                })
                .collect()
        };
        proto::ModelInfo {
            id: "gp_test".into(),
            inputs: cols(inputs),
            outputs: cols(outputs),
            ..Default::default()
        }
    }

    #[test]
    fn a_model_must_map_the_enabled_joints_to_the_hand_position() {
        assert!(check_model_columns(&info(&["q1", "q2"], &["x", "y", "z"]), 2).is_ok());
        let wrong = check_model_columns(&info(&["q1", "q2", "q3"], &["x", "y", "z"]), 2)
            .unwrap_err()
            .to_string();
        assert!(wrong.contains("q1,q2,q3 -> x,y,z"), "{wrong}");
        assert!(wrong.contains("needs inputs q1,q2"), "{wrong}");
        assert!(check_model_columns(&info(&["q2", "q1"], &["x", "y", "z"]), 2).is_err());
        assert!(check_model_columns(&info(&["q1", "q2"], &["x", "y"]), 2).is_err());
    }

    #[test]
    fn an_answer_unpacks_the_jacobian_row_by_output() {
        let r = proto::LearnResponse {
            mean: matrix(Some(&[1.0, 2.0, 3.0])),
            jacobian: matrix(Some(&[10.0, 11.0, 20.0, 21.0, 30.0, 31.0])),
            ..Default::default()
        };
        let a = answer_of(&r, &[0.1, 0.2]).unwrap();
        assert_eq!(a.x, [1.0, 2.0, 3.0]);
        assert_eq!(
            a.jacobian,
            [vec![10.0, 11.0], vec![20.0, 21.0], vec![30.0, 31.0]]
        );
        let short = proto::LearnResponse {
            mean: matrix(Some(&[1.0, 2.0])),
            ..Default::default()
        };
        assert!(answer_of(&short, &[0.1, 0.2]).is_err());
    }
}
