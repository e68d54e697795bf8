//! Per-row observation noise by group (DESIGN §3: transferred rows are evidence, not truth).
//!
//! A training set concatenated from several data sets (the arm's own rows first, then rows
//! transferred from another robot) gives each data set, a **group**, its own noise variance:
//!
//! y_i = f(x_i) + ε_i,  ε_i ~ N(0, σ²_{g(i)}),  so  K_y = K_f + diag(σ²_{g(i)}) (+ jitter).
//!
//! A group whose rows disagree with the others (a wrong transfer) gets a large σ²_g from the
//! marginal likelihood, and its rows then weigh little in the posterior: the weight of row i
//! in the posterior mean scales like 1/σ²_{g(i)}.
//!
//! **Group 0 is the model's own data** (the first data set); its σ²_0 is the kernel's
//! [`SeArdParams::noise_var`](crate::gp::SeArdParams), which everything that uses "the model's
//! noise" uses: prediction with `include_noise`, and online learning (new samples are the arm's
//! own). The other groups' noise matters only while training.
//!
//! Each group's noise is [`NoiseMode::Fitted`] (by the marginal likelihood, with the other
//! hyperparameters), [`NoiseMode::Given`] (fixed), or [`NoiseMode::Shared`] (σ²_g = σ²_0).

use crate::gp::error::GpError;
use crate::gp::kernel::NOISE_VAR_MAX;

/// How one group's noise variance is set in a hyperparameter fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NoiseMode {
    /// Fitted by the marginal likelihood with the other hyperparameters (its own ln σ²_g in θ).
    Fitted,
    /// Fixed at this value (standardized units, in (0, [`NOISE_VAR_MAX`]]).
    Given(f64),
    /// The same as group 0's: σ²_g = σ²_0 (one parameter for both).
    Shared,
}

/// The noise of a training set by row group: row i has variance `noise_vars[row_groups[i]]`.
///
/// Plain data with a [`NoiseGroups::validate`]; `noise_vars[0]` is group 0's noise and must
/// equal the kernel's `noise_var` wherever both are given (the models check it).
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseGroups {
    /// g(i) for every row, each in 0..noise_vars.len().
    pub row_groups: Vec<u32>,
    /// σ²_g for every group g (standardized units, each in (0, [`NOISE_VAR_MAX`]]).
    pub noise_vars: Vec<f64>,
}

impl NoiseGroups {
    /// `rows` rows, all in group 0 with noise `noise_var`: one shared noise, as without groups.
    pub fn single(rows: usize, noise_var: f64) -> Self {
        Self {
            row_groups: vec![0; rows],
            noise_vars: vec![noise_var],
        }
    }

    /// Consecutive blocks of `counts[g]` rows in group g (data sets concatenated in order),
    /// with the noise `noise_vars[g]` each.
    pub fn from_counts(counts: &[usize], noise_vars: Vec<f64>) -> Self {
        let row_groups = counts
            .iter()
            .enumerate()
            .flat_map(|(g, &c)| std::iter::repeat_n(g as u32, c))
            .collect();
        Self {
            row_groups,
            noise_vars,
        }
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.row_groups.len()
    }

    /// Number of groups G.
    pub fn groups(&self) -> usize {
        self.noise_vars.len()
    }

    /// σ²_{g(i)}.
    #[inline]
    pub fn row_noise(&self, i: usize) -> f64 {
        self.noise_vars[self.row_groups[i] as usize]
    }

    /// Rows in each group (length G).
    pub fn counts(&self) -> Vec<usize> {
        group_counts(&self.row_groups, self.groups())
    }

    /// Whether every row has the same noise (one group, or every group at one value).
    pub fn is_uniform(&self) -> bool {
        self.noise_vars.iter().all(|v| *v == self.noise_vars[0])
    }

    /// Mean of σ²_{g(i)} over the rows, as Σ_g (n_g / n) σ²_g (exactly σ² when uniform).
    pub(crate) fn mean_noise(&self) -> f64 {
        if self.is_uniform() {
            return self.noise_vars.first().copied().unwrap_or(0.0);
        }
        let n = self.rows().max(1) as f64;
        self.counts()
            .iter()
            .zip(&self.noise_vars)
            .map(|(&c, v)| c as f64 / n * v)
            .sum()
    }

    /// Checks `rows` labels, at least one group, every label below G, every σ²_g in
    /// (0, [`NOISE_VAR_MAX`]] and σ²_0 = `kernel_noise` (group 0's noise is the kernel's).
    pub fn validate(&self, rows: usize, kernel_noise: f64) -> Result<(), GpError> {
        if self.row_groups.len() != rows {
            return Err(GpError::DimensionMismatch {
                what: "row_groups",
                expected: rows,
                got: self.row_groups.len(),
            });
        }
        if self.noise_vars.is_empty() {
            return Err(GpError::InvalidParameter {
                name: "noise_vars",
                reason: "give at least group 0's noise variance".into(),
            });
        }
        for (g, v) in self.noise_vars.iter().enumerate() {
            if !(v.is_finite() && *v > 0.0 && *v <= NOISE_VAR_MAX) {
                return Err(GpError::InvalidParameter {
                    name: "noise_vars",
                    reason: format!(
                        "group {g}: must be in (0, {NOISE_VAR_MAX:e}] (standardized units), got \
                         {v:e}"
                    ),
                });
            }
        }
        if self.noise_vars[0] != kernel_noise {
            return Err(GpError::InvalidParameter {
                name: "noise_vars",
                reason: format!(
                    "group 0's noise {:e} must be the kernel's noise_var {kernel_noise:e}",
                    self.noise_vars[0]
                ),
            });
        }
        let g = self.noise_vars.len();
        if let Some(i) = self.row_groups.iter().position(|&r| r as usize >= g) {
            return Err(GpError::InvalidParameter {
                name: "row_groups",
                reason: format!(
                    "row {i} is in group {} but there are {g} groups",
                    self.row_groups[i]
                ),
            });
        }
        Ok(())
    }
}

/// Rows per group for `groups` groups.
pub(crate) fn group_counts(row_groups: &[u32], groups: usize) -> Vec<usize> {
    let mut counts = vec![0; groups];
    for &g in row_groups {
        if let Some(c) = counts.get_mut(g as usize) {
            *c += 1;
        }
    }
    counts
}

/// The rows each group contributes to a subsample of at most `budget` rows, **stratified** so
/// that no group swamps another: every group gets an equal share of the budget, or all its
/// rows if it has fewer, and what such small groups leave is shared equally among the others
/// (water-filling). Precisely: with the groups not yet served, share = ⌊budget left / their
/// number⌋; every group with at most `share` rows takes all of them and leaves the pool; this
/// repeats until no group left is that small; then each group left takes `share` rows, and the
/// remainder (fewer rows than groups left) goes one row each to the first of them in group
/// order. If all the rows fit in the budget, every row is taken.
///
/// The shares grow monotonically with the budget, so subsamples of growing size can be nested.
pub fn stratified_shares(counts: &[usize], budget: usize) -> Vec<usize> {
    let total: usize = counts.iter().sum();
    if total <= budget {
        return counts.to_vec();
    }
    let mut take = vec![0; counts.len()];
    let mut open: Vec<usize> = (0..counts.len()).filter(|&g| counts[g] > 0).collect();
    let mut left = budget;
    loop {
        if open.is_empty() {
            return take;
        }
        let share = left / open.len();
        let (small, large): (Vec<usize>, Vec<usize>) =
            open.iter().partition(|&&g| counts[g] <= share);
        if small.is_empty() {
            let extra = left - share * large.len();
            for (k, &g) in large.iter().enumerate() {
                take[g] = share + usize::from(k < extra);
            }
            return take;
        }
        for &g in &small {
            take[g] = counts[g];
            left -= counts[g];
        }
        open = large;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force of the stated rule: the largest equal cap c (rows min(n_g, c) each) whose
    /// total stays within the budget, then the remainder one row each to the first groups
    /// still above the cap.
    fn brute(counts: &[usize], budget: usize) -> Vec<usize> {
        let total: usize = counts.iter().sum();
        if total <= budget {
            return counts.to_vec();
        }
        let at = |c: usize| counts.iter().map(|&n| n.min(c)).sum::<usize>();
        let mut cap = 0;
        while at(cap + 1) <= budget {
            cap += 1;
        }
        let mut take: Vec<usize> = counts.iter().map(|&n| n.min(cap)).collect();
        let mut left = budget - at(cap);
        for (g, &n) in counts.iter().enumerate() {
            if left > 0 && n > cap {
                take[g] += 1;
                left -= 1;
            }
        }
        take
    }

    #[test]
    fn the_stratified_shares_follow_the_stated_rule() {
        // The arm's own 1 500 rows and 28 800 transferred ones, 2 000 at most: 1 000 each.
        assert_eq!(stratified_shares(&[1500, 28_800], 2000), vec![1000, 1000]);
        // A small group takes all its rows and the rest is shared by the others.
        assert_eq!(
            stratified_shares(&[100, 5000, 3000], 2000),
            vec![100, 950, 950]
        );
        // Redistribution cascades: 80 is above the first share (75) but below the second (96).
        assert_eq!(
            stratified_shares(&[10, 80, 500, 900], 300),
            vec![10, 80, 105, 105]
        );
        // The remainder goes one row each to the first large groups.
        assert_eq!(
            stratified_shares(&[1000, 1000, 1000], 100),
            vec![34, 33, 33]
        );
        // Everything fits: every row; empty groups take none.
        assert_eq!(stratified_shares(&[10, 0, 30], 100), vec![10, 0, 30]);
        assert_eq!(stratified_shares(&[0, 50, 0], 20), vec![0, 20, 0]);
        // Against the brute force, and always exactly min(total, budget) rows, monotone in
        // the budget (so nested subsamples are possible).
        let cases: [&[usize]; 6] = [
            &[1, 2, 3],
            &[7, 7, 7, 7],
            &[0, 13, 1, 40, 5],
            &[100, 1],
            &[3],
            &[25, 50, 75, 100],
        ];
        for counts in cases {
            let total: usize = counts.iter().sum();
            let mut before = vec![0; counts.len()];
            for budget in 0..=total + 3 {
                let got = stratified_shares(counts, budget);
                assert_eq!(got, brute(counts, budget), "{counts:?} budget {budget}");
                assert_eq!(got.iter().sum::<usize>(), total.min(budget));
                assert!(got.iter().zip(counts).all(|(t, n)| t <= n));
                assert!(got.iter().zip(&before).all(|(a, b)| a >= b), "monotone");
                before = got;
            }
        }
    }

    #[test]
    fn noise_groups_are_validated_against_the_rows_and_the_kernel() {
        let g = NoiseGroups::from_counts(&[2, 3], vec![0.01, 0.5]);
        assert_eq!(g.row_groups, vec![0, 0, 1, 1, 1]);
        assert_eq!(g.counts(), vec![2, 3]);
        assert_eq!(g.row_noise(3), 0.5);
        assert!(g.validate(5, 0.01).is_ok());
        // Mean noise Σ_g n_g/n σ²_g; uniform groups give σ² exactly.
        assert!((g.mean_noise() - (0.4 * 0.01 + 0.6 * 0.5)).abs() < 1e-15);
        assert_eq!(NoiseGroups::single(7, 0.3).mean_noise(), 0.3);
        let field = |e: GpError| e.field();
        assert_eq!(field(g.validate(4, 0.01).unwrap_err()), Some("row_groups"));
        assert_eq!(field(g.validate(5, 0.02).unwrap_err()), Some("noise_vars"));
        for bad in [0.0, -1.0, f64::NAN, 2e4] {
            let b = NoiseGroups::from_counts(&[2, 3], vec![0.01, bad]);
            assert_eq!(field(b.validate(5, 0.01).unwrap_err()), Some("noise_vars"));
        }
        let out_of_range = NoiseGroups {
            row_groups: vec![0, 2],
            noise_vars: vec![0.01, 0.1],
        };
        assert_eq!(
            field(out_of_range.validate(2, 0.01).unwrap_err()),
            Some("row_groups")
        );
    }
}
