//! Accuracy measures for regression outputs.

/// Normalized mean squared error averaged over outputs:
/// nMSE = (1/m) Σ_j MSE_j / Var(truth_j), with `pred` and `truth` row-major, `m` outputs
/// per row and the population variance. 0 is perfect; 1 is what predicting the mean of the
/// truth scores. An output whose truth is constant contributes its plain MSE.
pub fn nmse(pred: &[f64], truth: &[f64], m: usize) -> f64 {
    let n = truth.len() / m.max(1);
    if n == 0 || pred.len() != truth.len() {
        return f64::NAN;
    }
    (0..m)
        .map(|j| {
            let mean = (0..n).map(|i| truth[i * m + j]).sum::<f64>() / n as f64;
            let var = (0..n)
                .map(|i| (truth[i * m + j] - mean).powi(2))
                .sum::<f64>()
                / n as f64;
            let mse = (0..n)
                .map(|i| (pred[i * m + j] - truth[i * m + j]).powi(2))
                .sum::<f64>()
                / n as f64;
            if var > 0.0 { mse / var } else { mse }
        })
        .sum::<f64>()
        / m as f64
}

#[cfg(test)]
mod tests {
    use super::nmse;

    #[test]
    fn nmse_is_zero_for_a_perfect_fit_and_one_for_predicting_the_mean() {
        let truth = [1.0, 10.0, 2.0, 20.0, 3.0, 30.0];
        assert_eq!(nmse(&truth, &truth, 2), 0.0);
        let mean = [2.0, 20.0, 2.0, 20.0, 2.0, 20.0];
        assert!((nmse(&mean, &truth, 2) - 1.0).abs() < 1e-15);
    }
}
