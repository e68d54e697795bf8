//! Which rows of a data set a slice keeps (`DatasetService.Slice`, `mantra dataset slice`):
//! the pure selection logic, with no I/O, so the service can stream chunk by chunk.
//!
//! A slice is a pipeline of stages, each working on the rows the previous one kept, in stored
//! row order, never repeating a row:
//!
//! 1. **row ranges**: the union of half-open ranges `start..end` of 0-based row numbers (none:
//!    every row);
//! 2. **time range**: of those, the rows with `start_s ≤ t < end_s` on the time column (an
//!    unset bound is open);
//! 3. **every k-th row**: of those, the rows at positions `offset, offset + k, …`, counting
//!    positions among the rows kept by stages 1 and 2;
//! 4. **random fraction**: of those `n` rows, exactly `round(fraction · n)` are chosen for
//!    the new data set and the others form the complement.
//!
//! The random choice is Knuth's selection sampling (TAOCP vol. 2, 3.4.2, Algorithm S) on
//! SplitMix64 seeded with the request's seed: row `i` of the `n` (from 0) is kept when a
//! uniform integer below `n − i` is below the number of rows still to keep. It is chosen over
//! per-row Bernoulli draws because the count is exact (a 0.8 split of 1000 rows has 800 rows,
//! not "about 800"), over a seeded shuffle because it needs no index array (O(1) memory, one
//! pass in row order, so it streams), and it is still a uniformly random subset of that size.
//! Every step is integer arithmetic on a fixed generator, so the rows depend only on `n`,
//! `fraction` and `seed`: the same on every run, machine and replica. Uniform integers below
//! `m` come from SplitMix64 outputs `x` by rejection: `x` is redrawn while `x < 2^64 mod m`,
//! then `x mod m` is used.
//!
//! Stage 2 needs the count of its rows before stage 4 can size the split, so with a time
//! range the service reads the data twice: once to count ([`TimeCounter`]), once to copy
//! ([`Selector`]). Neither pass holds more than one chunk.

use crate::error::Error;

/// The most row ranges one request may give.
pub const MAX_ROW_RANGES: usize = 10_000;

/// A half-open range of row numbers, `start..end`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowRange {
    pub start: u64,
    pub end: u64,
}

/// A half-open time range, `start ≤ t < end`; `None` is open on that side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeRange {
    pub start: Option<f64>,
    pub end: Option<f64>,
}

impl TimeRange {
    pub fn contains(&self, t: f64) -> bool {
        self.start.is_none_or(|s| t >= s) && self.end.is_none_or(|e| t < e)
    }
}

impl std::fmt::Display for TimeRange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.start {
            Some(s) => write!(f, "[{s}, ")?,
            None => write!(f, "(-inf, ")?,
        }
        match self.end {
            Some(e) => write!(f, "{e})"),
            None => write!(f, "+inf)"),
        }
    }
}

/// A slice request's parameters, as the client gave them (see [`Spec::new`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Params {
    pub row_ranges: Vec<RowRange>,
    pub time_range: Option<TimeRange>,
    pub every: Option<u64>,
    pub every_offset: u64,
    pub fraction: Option<f64>,
    pub seed: u64,
    pub complement: bool,
}

/// A validated slice: what it selects, independent of any data set.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    /// Sorted, disjoint, non-adjacent ranges (their union); empty: every row.
    ranges: Vec<RowRange>,
    /// As given, to name a range in errors about the data set.
    given_ranges: Vec<RowRange>,
    time_range: Option<TimeRange>,
    every: Option<(u64, u64)>,
    fraction: Option<(f64, u64)>,
    complement: bool,
}

impl Spec {
    /// Checks every parameter that can be checked without the data set: each error is
    /// INVALID_ARGUMENT naming the field and the reason.
    pub fn new(p: Params) -> Result<Spec, Error> {
        if p.row_ranges.len() > MAX_ROW_RANGES {
            return Err(Error::invalid(
                "row_ranges",
                format!(
                    "{} ranges; at most {MAX_ROW_RANGES} are allowed",
                    p.row_ranges.len()
                ),
            ));
        }
        for (i, r) in p.row_ranges.iter().enumerate() {
            if r.start >= r.end {
                let what = if r.start == r.end {
                    "is empty"
                } else {
                    "is reversed"
                };
                return Err(Error::invalid(
                    format!("row_ranges[{i}]"),
                    format!(
                        "{}..{} {what}: ranges are half-open, start..end with start < end",
                        r.start, r.end
                    ),
                ));
            }
        }
        if let Some(t) = &p.time_range {
            for (field, bound) in [("time_range.start_s", t.start), ("time_range.end_s", t.end)] {
                if let Some(v) = bound
                    && !v.is_finite()
                {
                    return Err(Error::invalid(
                        field,
                        format!("must be finite (leave it unset for no bound), got {v}"),
                    ));
                }
            }
            match (t.start, t.end) {
                (None, None) => {
                    return Err(Error::invalid(
                        "time_range",
                        "neither start_s nor end_s is set; give at least one, or no time_range",
                    ));
                }
                (Some(s), Some(e)) if s >= e => {
                    return Err(Error::invalid(
                        "time_range",
                        format!(
                            "start_s {s} is not below end_s {e}: the range is half-open, \
                             start_s ≤ t < end_s, and would select nothing"
                        ),
                    ));
                }
                _ => {}
            }
        }
        let every = match p.every {
            Some(0) => {
                return Err(Error::invalid(
                    "every",
                    "must be ≥ 1 (1 keeps every row), got 0",
                ));
            }
            Some(k) => Some((k, p.every_offset)),
            None if p.every_offset != 0 => {
                return Err(Error::invalid(
                    "every_offset",
                    format!("is {} but every is not set", p.every_offset),
                ));
            }
            None => None,
        };
        let fraction = match p.fraction {
            Some(f) if !(f > 0.0 && f < 1.0) => {
                return Err(Error::invalid(
                    "fraction",
                    format!("must be strictly between 0 and 1, got {f}"),
                ));
            }
            Some(f) => Some((f, p.seed)),
            None => {
                if p.seed != 0 {
                    return Err(Error::invalid(
                        "seed",
                        format!("is {} but fraction is not set", p.seed),
                    ));
                }
                if p.complement {
                    return Err(Error::invalid(
                        "complement",
                        "needs fraction: the complement is the rows the random fraction did not \
                         choose",
                    ));
                }
                None
            }
        };
        Ok(Spec {
            ranges: merge(&p.row_ranges),
            given_ranges: p.row_ranges,
            time_range: p.time_range,
            every,
            fraction,
            complement: p.complement,
        })
    }

    pub fn time_range(&self) -> Option<TimeRange> {
        self.time_range
    }

    /// Whether a complement is stored too.
    pub fn complement(&self) -> bool {
        self.complement
    }

    /// The new data sets' sample rate from the source's: divided by k with `every`, unknown
    /// (0) with a random fraction (the spacing of the rows is irregular), else unchanged.
    pub fn sample_rate_hz(&self, source: f64) -> f64 {
        if self.fraction.is_some() {
            0.0
        } else if let Some((k, _)) = self.every {
            source / k as f64
        } else {
            source
        }
    }

    /// Checks the ranges against a data set of `rows` rows and returns how many rows stage 1
    /// keeps.
    pub fn rows_in_ranges(&self, rows: u64) -> Result<u64, Error> {
        if let Some((i, r)) = self
            .given_ranges
            .iter()
            .enumerate()
            .find(|(_, r)| r.end > rows)
        {
            return Err(Error::invalid(
                format!("row_ranges[{i}]"),
                format!(
                    "{}..{} ends past the data set's {rows} rows (half-open: the last row is {})",
                    r.start,
                    r.end,
                    rows.saturating_sub(1)
                ),
            ));
        }
        Ok(if self.ranges.is_empty() {
            rows
        } else {
            self.ranges.iter().map(|r| r.end - r.start).sum()
        })
    }

    /// The counts of every stage, from the rows after stage 1 and after stage 2 (equal
    /// without a time range); a stage that leaves no row is INVALID_ARGUMENT naming its field
    /// (`time` describes what stage 2 saw, for its message).
    pub fn plan(
        &self,
        source_rows: u64,
        after_row_ranges: u64,
        time: &TimeCounter,
    ) -> Result<Plan, Error> {
        let after_time_range = if self.time_range.is_some() {
            time.rows
        } else {
            after_row_ranges
        };
        if let (Some(range), 0) = (self.time_range, after_time_range) {
            let seen = match time.span {
                Some((lo, hi)) => format!("their times span [{lo}, {hi}]"),
                None => "there are none".to_owned(),
            };
            let whose = if self.ranges.is_empty() {
                "no row".to_owned()
            } else {
                format!("none of the {after_row_ranges} rows in row_ranges")
            };
            return Err(Error::invalid(
                "time_range",
                format!("{whose} has a time in {range}; {seen}"),
            ));
        }
        let after_every = match self.every {
            Some((k, offset)) if after_time_range > offset => {
                (after_time_range - offset - 1) / k + 1
            }
            Some((_, offset)) => {
                return Err(Error::invalid(
                    "every_offset",
                    format!(
                        "{offset} is not below the {after_time_range} rows left before every k-th \
                         row is taken; nothing would be kept"
                    ),
                ));
            }
            None => after_time_range,
        };
        let keep = match self.fraction {
            Some((f, _)) => {
                let keep = split_count(f, after_every);
                if keep == 0 {
                    return Err(Error::invalid(
                        "fraction",
                        format!(
                            "{f} of {after_every} rows rounds to 0 rows; the new data set would \
                             be empty"
                        ),
                    ));
                }
                if self.complement && keep == after_every {
                    return Err(Error::invalid(
                        "fraction",
                        format!(
                            "{f} of {after_every} rows rounds to all {after_every}; the \
                             complement would be empty"
                        ),
                    ));
                }
                keep
            }
            None => after_every,
        };
        Ok(Plan {
            source_rows,
            after_row_ranges,
            after_time_range,
            after_every,
            keep,
            rest: if self.complement {
                after_every - keep
            } else {
                0
            },
        })
    }
}

/// The rows a random `fraction` of `n` keeps: `round(fraction · n)`, half away from zero.
pub fn split_count(fraction: f64, n: u64) -> u64 {
    ((fraction * n as f64).round() as u64).min(n)
}

/// Sorted, disjoint and non-adjacent: the union of `ranges`.
fn merge(ranges: &[RowRange]) -> Vec<RowRange> {
    let mut sorted = ranges.to_vec();
    sorted.sort_by_key(|r| r.start);
    let mut out: Vec<RowRange> = Vec::with_capacity(sorted.len());
    for r in sorted {
        match out.last_mut() {
            Some(last) if r.start <= last.end => last.end = last.end.max(r.end),
            _ => out.push(r),
        }
    }
    out
}

/// Row counts after each stage, and the sizes of the outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    pub source_rows: u64,
    pub after_row_ranges: u64,
    pub after_time_range: u64,
    pub after_every: u64,
    /// Rows of the new data set.
    pub keep: u64,
    /// Rows of the complement (0 without one).
    pub rest: u64,
}

/// Membership in sorted disjoint ranges for rows visited in increasing order.
#[derive(Debug, Clone)]
struct RangeCursor {
    ranges: Vec<RowRange>,
    next: usize,
}

impl RangeCursor {
    fn new(ranges: &[RowRange]) -> Self {
        RangeCursor {
            ranges: ranges.to_vec(),
            next: 0,
        }
    }

    fn contains(&mut self, row: u64) -> bool {
        if self.ranges.is_empty() {
            return true;
        }
        while self.next < self.ranges.len() && self.ranges[self.next].end <= row {
            self.next += 1;
        }
        self.ranges
            .get(self.next)
            .is_some_and(|r| r.start <= row && row < r.end)
    }
}

/// The value in column `col` of row `row` of a row-major little-endian f64 block.
fn value_at(bytes: &[u8], cols: usize, row: usize, col: usize) -> f64 {
    let at = (row * cols + col) * 8;
    let mut b = [0u8; 8];
    b.copy_from_slice(&bytes[at..at + 8]);
    f64::from_le_bytes(b)
}

/// Checks that `bytes` holds whole rows of `cols` columns and returns how many.
fn rows_of(bytes: &[u8], cols: usize) -> Result<usize, Error> {
    let row_bytes = cols * 8;
    if cols == 0 || !bytes.len().is_multiple_of(row_bytes) {
        return Err(Error::Internal(format!(
            "a stored chunk of {} bytes is not whole rows of {cols} columns",
            bytes.len()
        )));
    }
    Ok(bytes.len() / row_bytes)
}

/// The first pass with a time range: counts the rows stages 1 and 2 keep, and the span of
/// the times stage 1 kept (for the message when none is in the range).
#[derive(Debug, Clone)]
pub struct TimeCounter {
    ranges: RangeCursor,
    time_range: Option<TimeRange>,
    pub rows: u64,
    pub span: Option<(f64, f64)>,
}

impl TimeCounter {
    pub fn new(spec: &Spec) -> Self {
        TimeCounter {
            ranges: RangeCursor::new(&spec.ranges),
            time_range: spec.time_range,
            rows: 0,
            span: None,
        }
    }

    /// Counts one chunk: `bytes` whole rows starting at row `row_start`, time in `time_col`.
    pub fn count(
        &mut self,
        bytes: &[u8],
        cols: usize,
        row_start: u64,
        time_col: usize,
    ) -> Result<(), Error> {
        let Some(range) = self.time_range else {
            return Ok(());
        };
        for r in 0..rows_of(bytes, cols)? {
            if !self.ranges.contains(row_start + r as u64) {
                continue;
            }
            let t = value_at(bytes, cols, r, time_col);
            self.span = Some(match self.span {
                Some((lo, hi)) => (lo.min(t), hi.max(t)),
                None => (t, t),
            });
            if range.contains(t) {
                self.rows += 1;
            }
        }
        Ok(())
    }
}

/// SplitMix64 (Steele, Lea, Flood 2014): the fixed generator of the random fraction.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..m` (`m ≥ 1`), by rejecting outputs below `2^64 mod m`.
    pub fn below(&mut self, m: u64) -> u64 {
        debug_assert!(m > 0);
        let m = m.max(1);
        let threshold = m.wrapping_neg() % m;
        loop {
            let x = self.next_u64();
            if x >= threshold {
                return x % m;
            }
        }
    }
}

/// Where a row goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dest {
    Drop,
    Keep,
    Rest,
}

/// The second pass: decides each row in order and copies its bytes to the new data set or
/// the complement.
#[derive(Debug, Clone)]
pub struct Selector {
    ranges: RangeCursor,
    time_range: Option<TimeRange>,
    every: Option<(u64, u64)>,
    /// Position among the rows kept by stages 1 and 2.
    position: u64,
    split: Option<Split>,
    complement: bool,
    pub kept: u64,
    pub rested: u64,
}

#[derive(Debug, Clone)]
struct Split {
    rng: SplitMix64,
    /// Rows of stage 3 not yet decided, and how many of them are still to be kept.
    undecided: u64,
    to_keep: u64,
}

impl Selector {
    pub fn new(spec: &Spec, plan: &Plan) -> Self {
        Selector {
            ranges: RangeCursor::new(&spec.ranges),
            time_range: spec.time_range,
            every: spec.every,
            position: 0,
            split: spec.fraction.map(|(_, seed)| Split {
                rng: SplitMix64::new(seed),
                undecided: plan.after_every,
                to_keep: plan.keep,
            }),
            complement: spec.complement,
            kept: 0,
            rested: 0,
        }
    }

    /// Where row number `row` (rows come in increasing order) with time `time` goes; `time`
    /// is only read with a time range.
    pub fn decide(&mut self, row: u64, time: impl FnOnce() -> f64) -> Dest {
        if !self.ranges.contains(row) {
            return Dest::Drop;
        }
        if let Some(range) = self.time_range
            && !range.contains(time())
        {
            return Dest::Drop;
        }
        let position = self.position;
        self.position += 1;
        if let Some((k, offset)) = self.every
            && (position < offset || !(position - offset).is_multiple_of(k))
        {
            return Dest::Drop;
        }
        let dest = match &mut self.split {
            None => Dest::Keep,
            // More rows than the plan counted: the data changed under us; never kept, and the
            // service's count check reports it.
            Some(s) if s.undecided == 0 => Dest::Drop,
            Some(s) => {
                let keep = s.rng.below(s.undecided) < s.to_keep;
                s.undecided -= 1;
                if keep {
                    s.to_keep -= 1;
                    Dest::Keep
                } else {
                    Dest::Rest
                }
            }
        };
        match dest {
            Dest::Keep => self.kept += 1,
            Dest::Rest if self.complement => self.rested += 1,
            Dest::Rest => return Dest::Drop,
            Dest::Drop => {}
        }
        dest
    }

    /// Decides the rows of one chunk (`bytes`, whole rows from row `row_start`) and appends
    /// the bytes of the kept rows to `keep` and of the complement's to `rest`.
    pub fn take(
        &mut self,
        bytes: &[u8],
        cols: usize,
        row_start: u64,
        time_col: Option<usize>,
        keep: &mut Vec<u8>,
        rest: &mut Vec<u8>,
    ) -> Result<(), Error> {
        let row_bytes = cols * 8;
        let rows = rows_of(bytes, cols)?;
        if self.time_range.is_some() && time_col.is_none_or(|c| c >= cols) {
            return Err(Error::Internal(
                "a time range without a time column reached the selector".into(),
            ));
        }
        for r in 0..rows {
            let dest = self.decide(row_start + r as u64, || {
                value_at(bytes, cols, r, time_col.unwrap_or(0))
            });
            let row = &bytes[r * row_bytes..(r + 1) * row_bytes];
            match dest {
                Dest::Keep => keep.extend_from_slice(row),
                Dest::Rest => rest.extend_from_slice(row),
                Dest::Drop => {}
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::encode_f64s;

    fn spec(p: Params) -> Spec {
        Spec::new(p).unwrap()
    }

    fn field(e: Error) -> String {
        match e {
            Error::InvalidArgument { field, .. } => field,
            other => panic!("not INVALID_ARGUMENT: {other:?}"),
        }
    }

    fn rr(start: u64, end: u64) -> RowRange {
        RowRange { start, end }
    }

    /// Runs a spec over `values` (cols columns, time in column 0) in chunks of `chunk_rows`,
    /// returning the kept and complement rows' first values.
    fn run(spec: &Spec, values: &[f64], cols: usize, chunk_rows: usize) -> (Vec<f64>, Vec<f64>) {
        let rows = (values.len() / cols) as u64;
        let after_rows = spec.rows_in_ranges(rows).unwrap();
        let mut counter = TimeCounter::new(spec);
        for (i, chunk) in values.chunks(chunk_rows * cols).enumerate() {
            counter
                .count(&encode_f64s(chunk), cols, (i * chunk_rows) as u64, 0)
                .unwrap();
        }
        let plan = spec.plan(rows, after_rows, &counter).unwrap();
        let mut sel = Selector::new(spec, &plan);
        let (mut keep, mut rest) = (Vec::new(), Vec::new());
        for (i, chunk) in values.chunks(chunk_rows * cols).enumerate() {
            sel.take(
                &encode_f64s(chunk),
                cols,
                (i * chunk_rows) as u64,
                Some(0),
                &mut keep,
                &mut rest,
            )
            .unwrap();
        }
        assert_eq!((sel.kept, sel.rested), (plan.keep, plan.rest));
        let firsts = |b: &[u8]| {
            crate::codec::decode_f64s(b)
                .unwrap()
                .chunks(cols)
                .map(|r| r[0])
                .collect()
        };
        (firsts(&keep), firsts(&rest))
    }

    fn rows(n: usize) -> Vec<f64> {
        (0..n).flat_map(|i| [i as f64, -(i as f64)]).collect()
    }

    #[test]
    fn ranges_are_a_union_in_row_order_and_must_lie_inside() {
        let s = spec(Params {
            row_ranges: vec![rr(8, 10), rr(0, 3), rr(2, 5), rr(5, 6)],
            ..Default::default()
        });
        assert_eq!(s.ranges, vec![rr(0, 6), rr(8, 10)]);
        assert_eq!(s.rows_in_ranges(10).unwrap(), 8);
        let (keep, rest) = run(&s, &rows(10), 2, 3);
        assert_eq!(keep, vec![0., 1., 2., 3., 4., 5., 8., 9.]);
        assert!(rest.is_empty());
        assert_eq!(field(s.rows_in_ranges(9).unwrap_err()), "row_ranges[0]");
    }

    #[test]
    fn every_counts_positions_among_the_rows_already_kept() {
        let s = spec(Params {
            row_ranges: vec![rr(5, 20)],
            every: Some(4),
            every_offset: 1,
            ..Default::default()
        });
        let (keep, _) = run(&s, &rows(30), 2, 7);
        assert_eq!(keep, vec![6., 10., 14., 18.]);
        assert_eq!(s.sample_rate_hz(100.0), 25.0);
    }

    #[test]
    fn a_time_range_is_half_open_and_works_on_unsorted_times() {
        let times = [0.5, 3.0, 1.5, 2.9, 1.0, 1.5, 4.0];
        let values: Vec<f64> = times.iter().flat_map(|t| [*t, 0.0]).collect();
        let s = spec(Params {
            time_range: Some(TimeRange {
                start: Some(1.5),
                end: Some(3.0),
            }),
            ..Default::default()
        });
        assert_eq!(run(&s, &values, 2, 2).0, vec![1.5, 2.9, 1.5]);
        let open = spec(Params {
            time_range: Some(TimeRange {
                start: None,
                end: Some(1.5),
            }),
            ..Default::default()
        });
        assert_eq!(run(&open, &values, 2, 3).0, vec![0.5, 1.0]);
    }

    #[test]
    fn the_split_has_an_exact_count_is_disjoint_covers_and_is_reproducible() {
        for (n, f, seed) in [
            (1000usize, 0.8, 7u64),
            (10, 0.5, 0),
            (333, 0.01, 99),
            (2, 0.5, 1),
        ] {
            let s = spec(Params {
                fraction: Some(f),
                seed,
                complement: true,
                ..Default::default()
            });
            let (keep, rest) = run(&s, &rows(n), 2, 64);
            assert_eq!(keep.len() as u64, split_count(f, n as u64));
            let mut all: Vec<f64> = keep.iter().chain(&rest).copied().collect();
            assert!(keep.windows(2).all(|w| w[0] < w[1]), "row order kept");
            assert!(rest.windows(2).all(|w| w[0] < w[1]), "row order kept");
            all.sort_by(f64::total_cmp);
            assert_eq!(all, (0..n).map(|i| i as f64).collect::<Vec<_>>());
            // The chunking does not matter, the seed does.
            assert_eq!(run(&s, &rows(n), 2, 1), (keep.clone(), rest.clone()));
            if n >= 10 {
                let other = spec(Params {
                    fraction: Some(f),
                    seed: seed + 1,
                    complement: true,
                    ..Default::default()
                });
                assert_ne!(run(&other, &rows(n), 2, 64).0, keep);
            }
        }
    }

    /// Pins the algorithm: a change to the generator, the rejection or the sampling would
    /// give replicas or releases different splits for one seed.
    #[test]
    fn the_split_of_a_seed_is_pinned() {
        let s = spec(Params {
            fraction: Some(0.5),
            seed: 7,
            ..Default::default()
        });
        let (keep, _) = run(&s, &rows(12), 2, 5);
        // Also computed by an independent Python implementation of the documented algorithm.
        assert_eq!(keep, vec![0., 1., 4., 7., 8., 11.]);
        let mut g = SplitMix64::new(0);
        // SplitMix64's published first output for seed 0.
        assert_eq!(g.next_u64(), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    fn below_is_uniform_enough_and_in_range() {
        let mut g = SplitMix64::new(3);
        let mut counts = [0u32; 6];
        for _ in 0..60_000 {
            counts[g.below(6) as usize] += 1;
        }
        assert!(
            counts.iter().all(|&c| (9_500..10_500).contains(&c)),
            "{counts:?}"
        );
        assert_eq!(g.below(1), 0);
        assert!(g.below(u64::MAX) < u64::MAX);
    }

    #[test]
    fn every_bad_parameter_names_its_field() {
        let bad = |p: Params| field(Spec::new(p).unwrap_err());
        assert_eq!(
            bad(Params {
                row_ranges: vec![rr(0, 5), rr(5, 5)],
                ..Default::default()
            }),
            "row_ranges[1]"
        );
        assert_eq!(
            bad(Params {
                row_ranges: vec![rr(6, 5)],
                ..Default::default()
            }),
            "row_ranges[0]"
        );
        assert_eq!(
            bad(Params {
                row_ranges: vec![rr(0, 1); MAX_ROW_RANGES + 1],
                ..Default::default()
            }),
            "row_ranges"
        );
        for (start, end, f) in [
            (Some(f64::NAN), None, "time_range.start_s"),
            (None, Some(f64::INFINITY), "time_range.end_s"),
            (Some(2.0), Some(1.0), "time_range"),
            (Some(1.0), Some(1.0), "time_range"),
            (None, None, "time_range"),
        ] {
            assert_eq!(
                bad(Params {
                    time_range: Some(TimeRange { start, end }),
                    ..Default::default()
                }),
                f
            );
        }
        assert_eq!(
            bad(Params {
                every: Some(0),
                ..Default::default()
            }),
            "every"
        );
        assert_eq!(
            bad(Params {
                every_offset: 3,
                ..Default::default()
            }),
            "every_offset"
        );
        for f in [0.0, 1.0, -0.1, 1.5, f64::NAN, f64::INFINITY] {
            assert_eq!(
                bad(Params {
                    fraction: Some(f),
                    ..Default::default()
                }),
                "fraction"
            );
        }
        assert_eq!(
            bad(Params {
                seed: 1,
                ..Default::default()
            }),
            "seed"
        );
        assert_eq!(
            bad(Params {
                complement: true,
                ..Default::default()
            }),
            "complement"
        );
    }

    #[test]
    fn a_stage_that_empties_the_selection_is_named() {
        let none = TimeCounter::new(&spec(Params::default()));
        let s = spec(Params {
            every: Some(2),
            every_offset: 10,
            ..Default::default()
        });
        assert_eq!(field(s.plan(10, 10, &none).unwrap_err()), "every_offset");
        let s = spec(Params {
            fraction: Some(0.04),
            ..Default::default()
        });
        assert_eq!(field(s.plan(10, 10, &none).unwrap_err()), "fraction");
        let s = spec(Params {
            fraction: Some(0.96),
            complement: true,
            ..Default::default()
        });
        assert_eq!(field(s.plan(10, 10, &none).unwrap_err()), "fraction");
        // Without a complement, a fraction that rounds to every row is fine.
        let s = spec(Params {
            fraction: Some(0.96),
            ..Default::default()
        });
        assert_eq!(s.plan(10, 10, &none).unwrap().keep, 10);
        let s = spec(Params {
            time_range: Some(TimeRange {
                start: Some(100.0),
                end: None,
            }),
            ..Default::default()
        });
        let mut counter = TimeCounter::new(&s);
        counter
            .count(&encode_f64s(&[0.0, 1.0, 2.0]), 1, 0, 0)
            .unwrap();
        let e = s.plan(3, 3, &counter).unwrap_err();
        assert!(e.to_string().contains("[0, 2]"), "{e}");
        assert_eq!(field(e), "time_range");
    }

    #[test]
    fn a_chunk_that_is_not_whole_rows_is_internal() {
        let s = spec(Params::default());
        let plan = s.plan(1, 1, &TimeCounter::new(&s)).unwrap();
        let e = Selector::new(&s, &plan)
            .take(&[0u8; 12], 1, 0, None, &mut Vec::new(), &mut Vec::new())
            .unwrap_err();
        assert!(matches!(e, Error::Internal(_)), "{e:?}");
    }
}
