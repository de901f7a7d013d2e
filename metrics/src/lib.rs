//! How far an estimate is from the truth: Lin's concordance correlation coefficient ρ_c, weighted
//! mean absolute percentage error (wMAPE), MAE, RMSE, maximum absolute error and PSNR.
//!
//! `actual` is the reference (the exact tracer), `forecast` the estimate. Everything accumulates in
//! f64 with Neumaier-compensated sums and centred second moments (two passes), so a million values
//! give the same answer in any order up to rounding, and no cancellation spoils ρ_c when values are
//! large and close.
//!
//! Defined behaviour at the edges, never a silent NaN:
//! - empty input, a length mismatch or a non-finite value is a [`MetricError`];
//! - wMAPE with Σ|actual| = 0 is [`MetricError::ZeroActualSum`] (the ratio is undefined);
//! - ρ_c when both series are constant and equal is 1 (perfect agreement); when the denominator
//!   `var(a) + var(f) + (mean(a) − mean(f))²` is zero otherwise cannot happen;
//! - PSNR of identical images is `f64::INFINITY`.

/// Errors from metrics, with the offending sizes or index.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    #[error("no values to compare")]
    Empty,
    #[error("{actual} actual values but {forecast} forecast values")]
    LengthMismatch { actual: usize, forecast: usize },
    #[error("value {index} of the {series} series is {value}, not a finite number")]
    NonFinite {
        series: &'static str,
        index: usize,
        value: f64,
    },
    #[error("the actual values sum to zero in absolute value, so wMAPE is undefined")]
    ZeroActualSum,
    #[error("PSNR peak {peak} must be finite and > 0")]
    InvalidPeak { peak: f64 },
}

/// A compensated (Neumaier) sum: exact to within a couple of ulps of the total, whatever the order.
#[derive(Debug, Default, Clone, Copy)]
pub struct CompensatedSum {
    sum: f64,
    compensation: f64,
}

impl CompensatedSum {
    /// Adds one value.
    pub fn add(&mut self, x: f64) {
        let t = self.sum + x;
        if self.sum.abs() >= x.abs() {
            self.compensation += (self.sum - t) + x;
        } else {
            self.compensation += (x - t) + self.sum;
        }
        self.sum = t;
    }

    /// The sum so far.
    pub fn total(&self) -> f64 {
        self.sum + self.compensation
    }
}

/// The compensated sum of an iterator.
pub fn sum(values: impl IntoIterator<Item = f64>) -> f64 {
    let mut s = CompensatedSum::default();
    for v in values {
        s.add(v);
    }
    s.total()
}

fn check(actual: &[f64], forecast: &[f64]) -> Result<(), MetricError> {
    if actual.len() != forecast.len() {
        return Err(MetricError::LengthMismatch {
            actual: actual.len(),
            forecast: forecast.len(),
        });
    }
    if actual.is_empty() {
        return Err(MetricError::Empty);
    }
    for (series, values) in [("actual", actual), ("forecast", forecast)] {
        if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(MetricError::NonFinite {
                series,
                index,
                value,
            });
        }
    }
    Ok(())
}

/// Lin's concordance correlation coefficient
/// `ρ_c = 2·cov(a, f) / (var(a) + var(f) + (mean(a) − mean(f))²)`, population moments.
pub fn concordance(actual: &[f64], forecast: &[f64]) -> Result<f64, MetricError> {
    check(actual, forecast)?;
    let n = actual.len() as f64;
    let mean_a = sum(actual.iter().copied()) / n;
    let mean_f = sum(forecast.iter().copied()) / n;
    let mut var_a = CompensatedSum::default();
    let mut var_f = CompensatedSum::default();
    let mut cov = CompensatedSum::default();
    for (&a, &f) in actual.iter().zip(forecast) {
        let (da, df) = (a - mean_a, f - mean_f);
        var_a.add(da * da);
        var_f.add(df * df);
        cov.add(da * df);
    }
    let (var_a, var_f, cov) = (var_a.total() / n, var_f.total() / n, cov.total() / n);
    let denominator = var_a + var_f + (mean_a - mean_f).powi(2);
    if denominator == 0.0 {
        return Ok(1.0);
    }
    Ok(2.0 * cov / denominator)
}

/// `Σ|a − f| / Σ|a|`.
pub fn wmape(actual: &[f64], forecast: &[f64]) -> Result<f64, MetricError> {
    check(actual, forecast)?;
    let denominator = sum(actual.iter().map(|a| a.abs()));
    if denominator == 0.0 {
        return Err(MetricError::ZeroActualSum);
    }
    Ok(sum(actual.iter().zip(forecast).map(|(a, f)| (a - f).abs())) / denominator)
}

/// Mean absolute error.
pub fn mae(actual: &[f64], forecast: &[f64]) -> Result<f64, MetricError> {
    check(actual, forecast)?;
    Ok(sum(actual.iter().zip(forecast).map(|(a, f)| (a - f).abs())) / actual.len() as f64)
}

/// Mean squared error.
pub fn mse(actual: &[f64], forecast: &[f64]) -> Result<f64, MetricError> {
    check(actual, forecast)?;
    Ok(sum(actual.iter().zip(forecast).map(|(a, f)| (a - f).powi(2))) / actual.len() as f64)
}

/// Root mean squared error.
pub fn rmse(actual: &[f64], forecast: &[f64]) -> Result<f64, MetricError> {
    Ok(mse(actual, forecast)?.sqrt())
}

/// Largest absolute error.
pub fn max_abs_error(actual: &[f64], forecast: &[f64]) -> Result<f64, MetricError> {
    check(actual, forecast)?;
    Ok(actual
        .iter()
        .zip(forecast)
        .map(|(a, f)| (a - f).abs())
        .fold(0.0, f64::max))
}

/// Peak signal-to-noise ratio in dB, `10·log10(peak² / MSE)`; `f64::INFINITY` when identical.
pub fn psnr(actual: &[f64], forecast: &[f64], peak: f64) -> Result<f64, MetricError> {
    if !(peak.is_finite() && peak > 0.0) {
        return Err(MetricError::InvalidPeak { peak });
    }
    let mse = mse(actual, forecast)?;
    if mse == 0.0 {
        return Ok(f64::INFINITY);
    }
    Ok(10.0 * (peak * peak / mse).log10())
}

/// Every metric at once, for reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub count: usize,
    pub concordance: f64,
    /// `None` when Σ|actual| = 0.
    pub wmape: Option<f64>,
    pub mae: f64,
    pub rmse: f64,
    pub max_abs_error: f64,
    /// PSNR with peak 1 (throughput), dB.
    pub psnr: f64,
}

/// All metrics of `forecast` against `actual`.
pub fn summarize(actual: &[f64], forecast: &[f64]) -> Result<Summary, MetricError> {
    Ok(Summary {
        count: actual.len(),
        concordance: concordance(actual, forecast)?,
        wmape: match wmape(actual, forecast) {
            Ok(w) => Some(w),
            Err(MetricError::ZeroActualSum) => None,
            Err(e) => return Err(e),
        },
        mae: mae(actual, forecast)?,
        rmse: rmse(actual, forecast)?,
        max_abs_error: max_abs_error(actual, forecast)?,
        psnr: psnr(actual, forecast, 1.0)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_values() {
        let a = [1.0, 2.0, 3.0, 4.0];
        let f = [1.5, 2.0, 2.0, 5.0];
        // |a − f| = 0.5, 0, 1, 1 → Σ 2.5; Σ|a| = 10.
        assert!((wmape(&a, &f).unwrap() - 0.25).abs() < 1e-15);
        assert!((mae(&a, &f).unwrap() - 0.625).abs() < 1e-15);
        // squares 0.25, 0, 1, 1 → mse 0.5625.
        assert!((rmse(&a, &f).unwrap() - 0.75).abs() < 1e-15);
        assert_eq!(max_abs_error(&a, &f).unwrap(), 1.0);
        // means 2.5 and 2.625; var a 1.25; var f: deviations −1.125, −0.625, −0.625, 2.375 →
        // squares 1.265625, 0.390625, 0.390625, 5.640625 → 7.6875 / 4 = 1.921875;
        // cov: (−1.5)(−1.125) + (−0.5)(−0.625) + (0.5)(−0.625) + (1.5)(2.375) = 5.25 / 4 = 1.3125.
        let expected = 2.0 * 1.3125 / (1.25 + 1.921875 + 0.125f64.powi(2));
        assert!((concordance(&a, &f).unwrap() - expected).abs() < 1e-15);
        assert!((psnr(&a, &f, 1.0).unwrap() - 10.0 * (1.0 / 0.5625f64).log10()).abs() < 1e-12);
        assert_eq!(concordance(&a, &a).unwrap(), 1.0);
    }

    #[test]
    fn edge_cases_are_defined() {
        assert_eq!(wmape(&[], &[]), Err(MetricError::Empty));
        assert!(matches!(
            mae(&[1.0], &[1.0, 2.0]),
            Err(MetricError::LengthMismatch { .. })
        ));
        assert!(matches!(
            concordance(&[1.0, f64::NAN], &[1.0, 2.0]),
            Err(MetricError::NonFinite {
                series: "actual",
                index: 1,
                ..
            })
        ));
        assert_eq!(
            wmape(&[0.0, 0.0], &[1.0, 0.0]),
            Err(MetricError::ZeroActualSum)
        );
        assert_eq!(concordance(&[2.0; 3], &[2.0; 3]).unwrap(), 1.0);
        assert_eq!(concordance(&[2.0; 3], &[1.0, 2.0, 3.0]).unwrap(), 0.0);
        assert_eq!(psnr(&[0.5], &[0.5], 1.0).unwrap(), f64::INFINITY);
        assert!(psnr(&[0.5], &[0.5], 0.0).is_err());
        let s = summarize(&[0.0, 0.0], &[0.0, 0.1]).unwrap();
        assert_eq!(s.wmape, None);
    }

    #[test]
    fn compensated_sum_is_exact_where_naive_is_not() {
        let values = [1e16, 1.0, -1e16, 1.0];
        assert_eq!(sum(values), 2.0);
        assert_ne!(values.iter().sum::<f64>(), 2.0);
    }
}
