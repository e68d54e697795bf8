//! The `mantra` command line. `serve` runs the server; every other command is a gRPC
//! client that takes `--server URL` (env `MANTRA_SERVER`) and `--json`, which prints
//! exactly one JSON object on stdout. A failing command prints the status code and the
//! message on stderr and exits non-zero.

mod alignments;
mod bag;
mod client;
mod datasets;
mod demo;
mod files;
pub mod jobfile;
mod jobs;
mod models;
mod progress;
mod serve;
mod sim;
mod slice;
mod values;

use crate::align::{Method, SignPolicy};
use crate::gp::ModelKind;
use clap::{Args, Parser, Subcommand};
pub use client::CliError;
pub use serve::{ServeArgs, parse};
use std::path::PathBuf;

/// mantra: alignment-based transfer learning for robot models, as a gRPC service.
#[derive(Debug, Parser)]
#[command(name = "mantra", version, about, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the gRPC server. Every option also comes from its MANTRA_* environment variable
    /// or a --config TOML file; flags win over the environment, which wins over the file.
    Serve(Box<serve::ServeArgs>),
    /// Make bearer tokens for the server's token file (--auth-tokens).
    Token(serve::TokenCommand),
    /// Check that a server answers SERVING (exit 0) or not (exit 1).
    Health(ClientOpts),
    /// Upload, list, show, download and delete data sets.
    Dataset(DatasetCommand),
    /// Fit, sweep, apply, show, list, delete and export alignments between data sets.
    Align(AlignCommand),
    /// Train, query, show, list, delete and export forward-kinematics models (GPs).
    Model(ModelCommand),
    /// Simulate the WAM or the Master arm and record data sets: tasks, joint trajectories,
    /// and control with a served GP.
    Sim(SimCommand),
    /// Submit files of batch jobs (fits, sweeps, transforms, trainings, experiments), and
    /// list, show, watch and cancel jobs.
    Job(JobCommand),
    /// Reproduce the paper's three experiments on an embedded server (a fresh SQLite file in
    /// --out) and write summary.json, report.md and the plots there.
    Demo(demo::DemoArgs),
}

#[derive(Debug, Args)]
pub struct ModelCommand {
    #[command(flatten)]
    pub opts: ClientOpts,
    #[command(subcommand)]
    pub action: ModelAction,
}

#[derive(Debug, Subcommand)]
pub enum ModelAction {
    /// Train a Gaussian-process model (joint angles → end-effector position by default) on
    /// one or more data sets. Prints id, kind, basis_vectors, hyperparameters
    /// {length_scales, signal_variance, noise_variance} (in the model's standardized units),
    /// train_nmse (MSE / variance on the training rows, averaged over outputs) and, per data
    /// set, the noise variance its rows had and the rows kept (see docs/dataset-noise.md).
    Train {
        /// Data set ids, comma-separated; the columns are resolved on the first and found by
        /// name in the others.
        #[arg(long, value_delimiter = ',', required = true)]
        dataset: Vec<String>,
        /// Input columns: roles (q, dq, ddq, tau or full role names) or column names,
        /// comma-separated. Default: the joint positions.
        #[arg(long, value_delimiter = ',')]
        inputs: Option<Vec<String>>,
        /// Output columns, like --inputs. Default: the end-effector position.
        #[arg(long, value_delimiter = ',')]
        outputs: Option<Vec<String>>,
        /// sogp (sparse online GP, bounded memory, learns online), exact, or sgpr (the
        /// variational sparse GP: inducing inputs and hyperparameters fitted to every row,
        /// for recordings of tens of thousands of rows; learns online like sogp).
        #[arg(long, value_enum, default_value = "sogp")]
        kind: ModelKind,
        /// sogp: the basis-vector budget (default 200); sgpr: the inducing inputs (default
        /// 500, at most 1200).
        #[arg(long, visible_alias = "inducing")]
        capacity: Option<u32>,
        /// sgpr: L-BFGS iterations of the bound on every row at most (default 40); with more
        /// than 20 000 rows, up to 200 iterations on a seeded sample of 10 000 rows run
        /// first.
        #[arg(long)]
        max_iterations: Option<u32>,
        /// sogp: novelty tolerance ε in [0, 1); a sample becomes a basis vector when its
        /// novelty γ (at most σ_f²) exceeds ε·σ_f² (default 1e-6).
        #[arg(long)]
        tolerance: Option<f64>,
        /// auto (fit by maximum marginal likelihood on ≤ 2000 rows) or a JSON file with
        /// length_scales, signal_variance and noise_variance.
        #[arg(long, default_value = "auto")]
        hyper: String,
        /// exact: the largest training set, also the limit for learning online (default 5000).
        #[arg(long)]
        max_rows: Option<u32>,
        /// Rows the hyperparameter fit uses at most (seeded subsample; default 2000, at most
        /// 5000). Each step is O(n³): fewer rows fit much faster.
        #[arg(long)]
        hyper_rows: Option<u32>,
        /// Seed of the hyperparameter fit's subsample and restarts.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The noise of each data set after the first (the first's is the kernel's), one per
        /// data set or a comma-separated list: fit (fitted with the hyperparameters), shared
        /// (the first data set's) or a variance in the model's standardized output units
        /// (given). Default: fit with fitted hyperparameters, shared with --hyper FILE.
        #[arg(long, value_delimiter = ',')]
        dataset_noise: Vec<String>,
        /// Drop each row of the data sets after the first whose residual against a GP of the
        /// first's rows exceeds K predictive standard deviations in any output.
        #[arg(long, value_name = "K")]
        filter_sigma: Option<f64>,
        /// Keep the data sets after the first only if they help predict the first's own rows:
        /// FOLDS contiguous blocks of the first data set held out in turn, models trained with
        /// and without the others; the others are dropped when the held-out error with them
        /// is larger (2..=20 blocks; the flag alone means 5).
        #[arg(long, value_name = "FOLDS", num_args = 0..=1, default_missing_value = "5")]
        transfer_guard: Option<u32>,
        /// A label for the model.
        #[arg(long, default_value = "")]
        name: String,
    },
    /// Predict for the rows of a CSV file holding the model's input columns (by name; other
    /// columns are ignored). Writes mean_<out>, var_<out> and, with --jacobian,
    /// d<out>_d<in>. Prints rows.
    Predict {
        /// Model id.
        id: String,
        /// Input CSV or .npy file holding the model's input columns (by name; a .npy file has
        /// them in the model's order unless --columns names its columns).
        #[arg(long)]
        input: PathBuf,
        /// Column names of a .npy --input, comma-separated.
        #[arg(long, value_delimiter = ',')]
        columns: Option<Vec<String>>,
        /// Also write the Jacobian of the mean.
        #[arg(long)]
        jacobian: bool,
        /// Variance of a new observation (adds the noise variance) instead of the latent one.
        #[arg(long)]
        include_noise: bool,
        /// Output CSV file ("-" = standard output).
        #[arg(short = 'o', long = "output")]
        output: PathBuf,
    },
    /// Show one model.
    Show { id: String },
    /// List models.
    List,
    /// Delete a model.
    Delete { id: String },
    /// Write the portable encoded mantra.v1.FittedModel to a file.
    Export {
        id: String,
        #[arg(short = 'o', long = "output")]
        output: PathBuf,
    },
}

#[derive(Debug, Args)]
pub struct JobCommand {
    #[command(flatten)]
    pub opts: ClientOpts,
    #[command(subcommand)]
    pub action: JobAction,
}

#[derive(Debug, Subcommand)]
pub enum JobAction {
    /// Submit a job file: .toml with [[jobs]] tables or .json with {"jobs": [...]}; each job
    /// has a kind (fit_alignment, sweep, transform, train_model, experiment) and the fields of
    /// the matching command's flags, with underscores (see docs/user-guide.md, Batch jobs).
    /// Every job is checked before any is stored. Prints {"jobs": [{id, kind, state}]}.
    Submit {
        file: PathBuf,
        /// Then follow the jobs to their end, as `job watch` does.
        #[arg(long)]
        watch: bool,
    },
    /// List jobs, oldest first. Prints {"jobs": [...]}.
    List {
        /// Only jobs in this state: queued, running, finished, failed or cancelled.
        #[arg(long)]
        state: Option<String>,
    },
    /// Show one job: id, kind, state, progress, attempts, result_id, result, error.
    Show { id: String },
    /// Follow jobs until every one has ended, with progress bars on stderr; then print their
    /// final states. Exits 1 if any did not finish.
    Watch {
        #[arg(required = true)]
        ids: Vec<String>,
    },
    /// Cancel a queued job, or stop a running one at its next check (within a second).
    Cancel { id: String },
}

#[derive(Debug, Args)]
pub struct SimCommand {
    #[command(flatten)]
    pub opts: ClientOpts,
    #[command(subcommand)]
    pub action: SimAction,
}

#[derive(Debug, Subcommand)]
pub enum SimAction {
    /// Record an arm doing a task at its own rate (WAM 500 Hz, Master 480 Hz), with columns
    /// t, q1..qn, dq1..dqn, ddq1..ddqn, tau1..taun, x, y, z.
    Record(sim::RecordArgs),
    /// Follow a joint trajectory (columns t, q1..qK of a CSV file or a stored data set) with
    /// the joint-space controller and record it like `record`. Targets outside the joint
    /// limits are clamped (counted in "clamped"); time starts at 0 at the first row.
    Track(sim::TrackArgs),
    /// Run one of the paper's experiments against --server and write summary.json,
    /// report.md and its plots to --out.
    Experiment(demo::ExperimentArgs),
}

/// Options shared by every client command.
#[derive(Clone, Args)]
pub struct ClientOpts {
    /// Server URL.
    #[arg(
        long,
        global = true,
        env = "MANTRA_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    pub server: String,
    /// Bearer token for a server with a token file (see `mantra token new`).
    #[arg(long, global = true, env = "MANTRA_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// PEM file of the CA (or the self-signed certificate) to trust for an https:// server;
    /// without it, the web's public roots.
    #[arg(long, global = true, env = "MANTRA_CA")]
    pub ca: Option<PathBuf>,
    /// Print exactly one JSON object on stdout.
    #[arg(long, global = true)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct DatasetCommand {
    #[command(flatten)]
    pub opts: ClientOpts,
    #[command(subcommand)]
    pub action: DatasetAction,
}

#[derive(Debug, Subcommand)]
pub enum DatasetAction {
    /// Upload a CSV file with a header row, or a 2-D little-endian .npy file (C order,
    /// float64/float32/int64/int32) with --columns. Prints every column's role; whatever was
    /// guessed or is missing is a warning on stderr (and in --json's "warnings").
    #[command(after_long_help = upload_help())]
    Upload {
        file: PathBuf,
        /// Name of the data set.
        #[arg(long)]
        name: String,
        /// Robot that recorded it.
        #[arg(long, default_value = "")]
        robot: String,
        /// Sample rate in Hz (0 = unknown).
        #[arg(long, default_value_t = 0.0)]
        sample_rate: f64,
        /// Column names for a .npy file, comma-separated.
        #[arg(long, value_delimiter = ',')]
        columns: Option<Vec<String>>,
        /// Roles set explicitly, NAME=ROLE[:JOINT], comma-separated (ROLE: time, q, dq, ddq,
        /// tau, ee, other or a full role name; JOINT: the 1-based joint number, default the
        /// digits that end the name). Columns not named here follow the naming rule.
        #[arg(long, value_delimiter = ',')]
        roles: Vec<String>,
        /// A file of NAME=ROLE[:JOINT] lines (# starts a comment), as --roles.
        #[arg(long)]
        roles_file: Option<PathBuf>,
        /// CSV delimiter: comma, tab, semicolon, whitespace or one character (default:
        /// detected from the header row).
        #[arg(long)]
        delimiter: Option<files::Delimiter>,
    },
    /// List data sets.
    List {
        /// Data sets per request (the command pages through all of them).
        #[arg(long, default_value_t = 100)]
        page_size: u32,
    },
    /// Show one data set's metadata.
    Show { id: String },
    /// Download a data set to CSV (values round-trip exactly).
    Download {
        id: String,
        /// Output CSV file.
        #[arg(short = 'o', long = "output")]
        output: PathBuf,
    },
    /// Delete a data set.
    Delete { id: String },
    /// Resample every column onto a new time grid with a not-a-knot cubic spline (needs a
    /// time column) and store the result as a new data set; prints it.
    Resample {
        id: String,
        /// Target sample rate in Hz.
        #[arg(long, conflicts_with = "like", required_unless_present = "like")]
        rate: Option<f64>,
        /// Use this data set's time column as the grid.
        #[arg(long)]
        like: Option<String>,
        /// Name of the new data set (default: "<name>-resampled").
        #[arg(long, default_value = "")]
        name: String,
    },
    /// Resample two data sets onto one time grid, start + k / rate over the overlap of their
    /// time ranges (not-a-knot cubic spline, every column), and store both: equal times, equal
    /// row counts, ready for a direct fit. Prints both data sets, the grid and the input rows
    /// each side lost outside it.
    ResampleCommon {
        /// First data set id.
        first: String,
        /// Second data set id.
        second: String,
        /// The grid's rate in Hz.
        #[arg(long, conflicts_with = "rate_of", required_unless_present = "rate_of")]
        rate: Option<f64>,
        /// Take the rate of one side: its sample rate, else its median time step.
        #[arg(long, value_enum)]
        rate_of: Option<RateOf>,
        /// Names of the two new data sets, FIRST,SECOND (default: "<name>-common").
        #[arg(long, value_delimiter = ',', num_args = 1)]
        names: Option<Vec<String>>,
    },
    /// Velocities and accelerations of position columns: a cubic smoothing spline per column
    /// over the time column (λ by GCV unless --smoothing says otherwise), its derivatives at
    /// every row. For joint positions q<i> the new columns are dq<i> and ddq<i> (other columns
    /// c: dc and ddc), replacing columns of those names in place, else appended. The positions
    /// are replaced by the smoothed values unless --keep-positions. Stores the result as a new
    /// data set and prints it with each column's λ, GCV score, degrees of freedom and
    /// residual std.
    Derive {
        id: String,
        /// Name of the new data set (default: "<name>-derived").
        #[arg(long = "store-as", default_value = "")]
        store_as: String,
        /// Columns to differentiate, comma-separated names, or a role alias (q, dq, ddq, tau,
        /// ee) for every column of that role (default: every joint-position column).
        #[arg(long, value_delimiter = ',', num_args = 1)]
        columns: Option<Vec<String>>,
        /// gcv (generalized cross-validation), noise=SIGMA (λ at which the RMS residual is
        /// SIGMA, the columns' units), lambda=L, or none (the interpolating spline: exact for
        /// noise-free data).
        #[arg(long, default_value = "gcv", value_parser = SmoothingArg::parse)]
        smoothing: SmoothingArg,
        /// Keep the selected columns as recorded instead of replacing them by the smoothed
        /// values.
        #[arg(long)]
        keep_positions: bool,
        /// Store only the time column, the selected columns and their derivatives.
        #[arg(long)]
        only_derived: bool,
    },
    /// Import a ROS 2 bag (MCAP): sensor_msgs/msg/JointState messages of one topic become a
    /// data set with columns t, q<i>, dq<i>, tau<i>.
    Import(bag::ImportArgs),
    /// Store a subset of a data set as a new data set: row ranges, every k-th row, a seeded
    /// random fraction (and its complement), or a time range.
    Slice(slice::SliceArgs),
}

/// `dataset upload --help`'s closing text: the file conventions and the naming rule.
fn upload_help() -> String {
    format!(
        "{}\n\n{}",
        files::CSV_CONVENTIONS,
        crate::dataset::NAMING_RULE
    )
}

/// Smoothing of `dataset derive`, `--smoothing`.
pub use values::SmoothingArg;

/// The side whose rate a common grid takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RateOf {
    First,
    Second,
}

/// The options of `--method lpa` (local direct fits blended by a Gaussian mixture).
#[derive(Debug, Args, Default, Clone)]
pub struct LpaArgs {
    /// LPA: clusters K (1..=64), or auto (the default): the smallest K in 1..=--max-clusters
    /// whose held-out MSE is within 5 % of the lowest (K = 1 is the direct fit).
    #[arg(long)]
    pub clusters: Option<String>,
    /// LPA with --clusters auto: the largest K tried (default 8).
    #[arg(long)]
    pub max_clusters: Option<u32>,
    /// LPA: the fewest rows a cluster may have (default max(20, 5 (J + 1))).
    #[arg(long)]
    pub min_cluster_rows: Option<u32>,
    /// LPA: seed of the mixture's subsample and k-means++ start (default 0).
    #[arg(long)]
    pub lpa_seed: Option<u64>,
    /// LPA: held-out share of the rows, the last ones (default 0.2, at most 0.5).
    #[arg(long)]
    pub holdout_fraction: Option<f64>,
    /// LPA with a fixed --clusters: skip the held-out fit.
    #[arg(long)]
    pub skip_holdout: bool,
}

#[derive(Debug, Args)]
pub struct AlignCommand {
    #[command(flatten)]
    pub opts: ClientOpts,
    #[command(subcommand)]
    pub action: AlignAction,
}

#[derive(Debug, Subcommand)]
pub enum AlignAction {
    /// Fit an alignment from a source data set to a target data set. Prints id, method,
    /// latent_dim, train_mse, explained_variance {source, target} and signs. train_mse is the
    /// mean squared error of the transferred training rows, in the target's standardized
    /// units (each target column divided by its standard deviation); direct: over all pairs,
    /// rough: over --pairs, else null.
    Fit {
        /// Source data set id.
        #[arg(long)]
        source: String,
        /// Target data set id.
        #[arg(long)]
        target: String,
        /// direct (paired rows), rough (no pairs needed), or the constrained bounded, sparse
        /// (paired) and rough-bounded (unpaired), solved with clarabel; these print "solver".
        #[arg(long, value_enum)]
        method: Method,
        /// Latent dimension J, or auto (direct: the sweep's rule; rough: the smallest J
        /// keeping 99% of the standardized variance on both sides).
        #[arg(long, default_value = "auto")]
        latent_dim: String,
        /// Source columns, comma-separated: role names (joint_position, joint_torque, …) or
        /// column names. Default: every column but time.
        #[arg(long, value_delimiter = ',')]
        source_columns: Option<Vec<String>>,
        /// Target columns, like --source-columns.
        #[arg(long, value_delimiter = ',')]
        target_columns: Option<Vec<String>>,
        /// Rough only: search (the default without --pairs: the best of the 2^J sign patterns
        /// by energy distance, or by a model of the target with --target-outputs), pairs (the
        /// default with --pairs), skewness or positive.
        #[arg(long, value_enum)]
        sign_policy: Option<SignPolicy>,
        /// Search only: target columns that the other target columns determine (names or
        /// roles, comma-separated, e.g. x,y,z or ee); the search then scores each sign pattern
        /// by a GP of the target's own rows from its other columns to these.
        #[arg(long, value_delimiter = ',')]
        target_outputs: Option<Vec<String>>,
        /// Search only: rows per side of the seeded subsamples (default 512, at most 4096).
        #[arg(long)]
        search_rows: Option<u32>,
        /// Search only: seed of the subsamples, the random starts and the target model
        /// (default 0).
        #[arg(long)]
        search_seed: Option<u64>,
        /// Known pairs SOURCE_ROW:TARGET_ROW for --sign-policy pairs, comma-separated.
        #[arg(long, value_delimiter = ',')]
        pairs: Option<Vec<String>>,
        /// Ridge regularization λ ≥ 0 (direct).
        #[arg(long, default_value_t = 0.0)]
        ridge: f64,
        /// A bound NAME=LO:HI on a target column's transferred values (repeatable).
        #[arg(long = "bound")]
        bounds: Vec<String>,
        /// Bound every target column to its data range widened by MARGIN × range.
        #[arg(long)]
        bounds_from_target: Option<f64>,
        /// Bound the target's joint positions to a robot's joint limits: wam or master.
        #[arg(long)]
        bounds_from_robot: Option<String>,
        /// Sparse: L1 weight on the entries of A.
        #[arg(long, default_value_t = 0.0)]
        l1: f64,
        #[command(flatten)]
        lpa: LpaArgs,
    },
    /// Held-out MSE (last 20% of the rows, target standardized units) for J = 1..max-dim,
    /// and the suggested J.
    Sweep {
        #[arg(long)]
        source: String,
        #[arg(long)]
        target: String,
        /// direct or lpa: a held-out error needs paired rows. lpa with --clusters auto (the
        /// default) sweeps K = 1..=--max-clusters at --latent-dim; with --clusters K it sweeps
        /// J = 1..=--max-dim at that K.
        #[arg(long, value_enum, default_value = "direct")]
        method: Method,
        /// Largest J (default: the smallest rank of the two sides).
        #[arg(long)]
        max_dim: Option<u32>,
        /// lpa sweep over K: the latent dimension (default: the direct sweep's suggestion).
        #[arg(long)]
        latent_dim: Option<u32>,
        #[command(flatten)]
        lpa: LpaArgs,
        #[arg(long, value_delimiter = ',')]
        source_columns: Option<Vec<String>>,
        #[arg(long, value_delimiter = ',')]
        target_columns: Option<Vec<String>>,
    },
    /// Transfer a stored data set into the target's space. Prints rows, cols, dataset_id.
    Transform {
        /// Alignment id.
        id: String,
        /// Data set holding the alignment's source columns (target columns with --inverse).
        #[arg(long, conflicts_with = "input", required_unless_present = "input")]
        dataset: Option<String>,
        /// Or a local CSV or .npy file of rows holding those columns (by name; a .npy file
        /// has them in the alignment's order unless --columns names its columns).
        #[arg(long)]
        input: Option<PathBuf>,
        /// Column names of a .npy --input, comma-separated.
        #[arg(long, value_delimiter = ',', requires = "input")]
        columns: Option<Vec<String>>,
        /// Write the transferred rows to this CSV file ("-" = standard output, the default
        /// without --store-as).
        #[arg(short = 'o', long = "output")]
        output: Option<PathBuf>,
        /// Also store the result as a new data set of this name (with --dataset only).
        #[arg(long, conflicts_with = "input")]
        store_as: Option<String>,
        /// Map target → source instead: the data set holds the alignment's target columns
        /// (direct: the reverse regression; rough: A⁻¹; lpa: the local reverse maps, fitted the
        /// other way, not the inverse of the forward map).
        #[arg(long)]
        inverse: bool,
    },
    /// Show one alignment.
    Show { id: String },
    /// List alignments.
    List,
    /// Delete an alignment.
    Delete { id: String },
    /// Write the portable encoded mantra.v1.FittedAlignment to a file.
    Export {
        id: String,
        #[arg(short = 'o', long = "output")]
        output: PathBuf,
    },
}

impl std::fmt::Debug for ClientOpts {
    /// Never prints the token.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientOpts")
            .field("server", &self.server)
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("ca", &self.ca)
            .field("json", &self.json)
            .finish()
    }
}

/// Runs a parsed command line.
pub async fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Serve(args) => serve::serve(*args).await,
        Command::Token(cmd) => serve::token(cmd),
        Command::Health(opts) => client::health(&opts).await,
        Command::Dataset(cmd) => datasets::run(&cmd.opts, cmd.action).await,
        Command::Align(cmd) => alignments::run(&cmd.opts, cmd.action).await,
        Command::Model(cmd) => models::run(&cmd.opts, cmd.action).await,
        Command::Sim(cmd) => match cmd.action {
            SimAction::Record(args) => sim::record(&cmd.opts, args).await,
            SimAction::Track(args) => sim::track(&cmd.opts, args).await,
            SimAction::Experiment(args) => demo::experiment(&cmd.opts, args).await,
        },
        Command::Job(cmd) => jobs::run(&cmd.opts, cmd.action).await,
        Command::Demo(args) => demo::demo(args).await,
    }
}
