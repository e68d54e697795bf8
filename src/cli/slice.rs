//! `mantra dataset slice`: a subset of a stored data set as a new data set
//! (`DatasetService.Slice`), e.g. a reproducible train/test split.

use super::ClientOpts;
use super::client::{CliError, dataset_client};
use super::datasets::info_json;
use crate::proto;
use clap::Args;
use serde_json::{Value, json};

/// The arguments of `dataset slice`.
#[derive(Debug, Args)]
#[command(
    after_help = "The selections form a pipeline, each stage working on the rows the previous one kept, in \
stored row order, never repeating a row: --rows, then --time, then --every, then --fraction. A stage \
that leaves no row is refused, naming it. The new data set keeps the columns, roles, joint indices \
and robot; its sample rate is divided by K with --every and unknown (0) with --fraction. The random \
choice is exact-count selection sampling on SplitMix64 (see SliceRequest in \
proto/mantra/v1/dataset.proto).

Examples:
  mantra dataset slice ds_… --rows 0..1000,2000..3000
  mantra dataset slice ds_… --time 1.5..3.0 --every 10
  mantra dataset slice ds_… --fraction 0.8 --seed 7 --name train --complement-name test"
)]
pub struct SliceArgs {
    /// The data set to take rows from.
    pub id: String,
    /// Row ranges, 0-based, comma-separated: START..END is half-open (END not included),
    /// START..=END includes END. Their union is kept; every range must lie inside the data set.
    #[arg(long, value_delimiter = ',', value_name = "RANGES", value_parser = parse_row_range)]
    pub rows: Vec<proto::RowRange>,
    /// A time range on the time column, half-open: START..END keeps START ≤ t < END; START..
    /// or ..END leave one side open. Needs a column of role time.
    #[arg(long, value_name = "START..END", allow_hyphen_values = true, value_parser = parse_time_range)]
    pub time: Option<proto::TimeRange>,
    /// Keep every K-th row of those selected so far (K ≥ 1).
    #[arg(long, value_name = "K")]
    pub every: Option<u64>,
    /// With --every: the position of the first row kept (0-based, among the rows selected so
    /// far).
    #[arg(long, value_name = "J", requires = "every")]
    pub offset: Option<u64>,
    /// Keep exactly round(F · n) of the n rows selected so far, chosen at random from --seed
    /// (0 < F < 1): the same seed gives the same rows on every run and server.
    #[arg(long, value_name = "F")]
    pub fraction: Option<f64>,
    /// With --fraction: the seed of the random choice (default 0).
    #[arg(long, value_name = "S", requires = "fraction")]
    pub seed: Option<u64>,
    /// With --fraction: also store the rows not chosen, as "<name>-rest" (the test set of a
    /// train/test split: disjoint from the new data set, together they hold every row the
    /// random choice was made from).
    #[arg(long, requires = "fraction")]
    pub complement: bool,
    /// With --fraction: store the complement under this name (implies --complement).
    #[arg(long, value_name = "NAME", requires = "fraction")]
    pub complement_name: Option<String>,
    /// Name of the new data set (default: "<name>-slice").
    #[arg(long, value_name = "NAME")]
    pub name: Option<String>,
}

/// `START..END` (half-open) or `START..=END` (inclusive), as a half-open range.
fn parse_row_range(text: &str) -> Result<proto::RowRange, String> {
    let bad = || format!("'{text}' is not START..END or START..=END (0-based row numbers)");
    let (start, end, inclusive) = match text.split_once("..=") {
        Some((s, e)) => (s, e, true),
        None => {
            let (s, e) = text.split_once("..").ok_or_else(bad)?;
            (s, e, false)
        }
    };
    let start: u64 = start.trim().parse().map_err(|_| bad())?;
    let end: u64 = end.trim().parse().map_err(|_| bad())?;
    let end = if inclusive {
        end.checked_add(1)
            .ok_or_else(|| format!("'{text}': the end {end} is the largest row number there is"))?
    } else {
        end
    };
    Ok(proto::RowRange { start, end })
}

/// `START..END`, `START..` or `..END`, in the time column's units.
fn parse_time_range(text: &str) -> Result<proto::TimeRange, String> {
    let (start, end) = text
        .split_once("..")
        .ok_or_else(|| format!("'{text}' is not START..END, START.. or ..END"))?;
    let bound = |s: &str| -> Result<Option<f64>, String> {
        let s = s.trim();
        if s.is_empty() {
            return Ok(None);
        }
        s.parse()
            .map(Some)
            .map_err(|_| format!("'{s}' in '{text}' is not a number"))
    };
    Ok(proto::TimeRange {
        start_s: bound(start)?,
        end_s: bound(end)?,
    })
}

pub async fn run(opts: &ClientOpts, args: SliceArgs) -> Result<(), CliError> {
    let complement = args.complement || args.complement_name.is_some();
    let request = proto::SliceRequest {
        id: args.id,
        row_ranges: args.rows,
        time_range: args.time,
        every: args.every,
        every_offset: args.offset.unwrap_or(0),
        fraction: args.fraction,
        seed: args.seed.unwrap_or(0),
        name: args.name.unwrap_or_default(),
        complement,
        complement_name: args.complement_name.unwrap_or_default(),
    };
    let seed = request.seed;
    let fraction = request.fraction;
    let reply = dataset_client(opts)
        .await?
        .slice(request)
        .await?
        .into_inner();
    let info = reply
        .dataset
        .as_ref()
        .ok_or_else(|| CliError::local("the server's reply has no data set"))?;
    let counts = reply.counts.unwrap_or_default();
    if opts.json {
        let mut v = info_json(info);
        v["complement"] = reply.complement.as_ref().map_or(Value::Null, info_json);
        v["counts"] = json!({
            "source_rows": counts.source_rows,
            "after_rows": counts.after_row_ranges,
            "after_time": counts.after_time_range,
            "after_every": counts.after_every,
        });
        if fraction.is_some() {
            v["seed"] = json!(seed);
        }
        println!("{v}");
        return Ok(());
    }
    super::datasets::print_info(opts, info);
    if let Some(c) = &reply.complement {
        println!(
            "complement:  {} ({}), {} rows, sha256 {}",
            c.id, c.name, c.rows, c.sha256
        );
    }
    println!(
        "rows:        {} in the source, {} after --rows, {} after --time, {} after --every{}",
        counts.source_rows,
        counts.after_row_ranges,
        counts.after_time_range,
        counts.after_every,
        match fraction {
            Some(f) => format!(", {} chosen by --fraction {f} --seed {seed}", info.rows),
            None => String::new(),
        }
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_ranges_are_half_open_or_inclusive() {
        let r = parse_row_range("10..20").unwrap();
        assert_eq!((r.start, r.end), (10, 20));
        let r = parse_row_range("10..=20").unwrap();
        assert_eq!((r.start, r.end), (10, 21));
        assert!(parse_row_range("10").is_err());
        assert!(parse_row_range("-1..3").is_err());
        assert!(parse_row_range("a..3").is_err());
        assert!(parse_row_range(&format!("0..={}", u64::MAX)).is_err());
        // Reversed ranges parse; the server refuses them naming the range.
        let r = parse_row_range("5..3").unwrap();
        assert_eq!((r.start, r.end), (5, 3));
    }

    #[test]
    fn time_ranges_may_be_open_on_one_side() {
        let t = parse_time_range("1.5..3.0").unwrap();
        assert_eq!((t.start_s, t.end_s), (Some(1.5), Some(3.0)));
        let t = parse_time_range("-2.5..").unwrap();
        assert_eq!((t.start_s, t.end_s), (Some(-2.5), None));
        let t = parse_time_range("..1e-3").unwrap();
        assert_eq!((t.start_s, t.end_s), (None, Some(1e-3)));
        assert!(parse_time_range("1.5").is_err());
        assert!(parse_time_range("x..2").is_err());
    }
}
