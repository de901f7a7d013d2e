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

#![deny(missing_docs)]
#![forbid(unsafe_code)]

/// Errors from metrics, with the offending sizes or index.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    #[error("no values to compare")]
    /// Nothing to compare.
    Empty,
    #[error("{actual} actual values but {forecast} forecast values")]
    /// The two series differ in length.
    LengthMismatch {
        /// Values of the actual series.
        actual: usize,
        /// Values of the forecast series.
        forecast: usize,
    },
    #[error("value {index} of the {series} series is {value}, not a finite number")]
    /// A value is NaN or infinite.
    NonFinite {
        /// `"actual"` or `"forecast"`.
        series: &'static str,
        /// Its position in the series.
        index: usize,
        /// The value itself.
        value: f64,
    },
    #[error("the actual values sum to zero in absolute value, so wMAPE is undefined")]
    /// wMAPE's denominator is zero.
    ZeroActualSum,
    #[error("PSNR peak {peak} must be finite and > 0")]
    /// The PSNR peak is not a positive finite number.
    InvalidPeak {
        /// The peak given.
        peak: f64,
    },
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

/// How well an estimate of throughput — and of occlusion, where there is one — agrees with the
/// exact answer over a set of rays: the one scores type every report uses (`eval`, `compare`,
/// `bench tradeoff`). A measure that is undefined for the data (any of them over no rays, wMAPE
/// when Σ|actual| = 0) is `None`, never NaN.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Scores {
    /// Rays compared.
    pub count: usize,
    /// Lin's ρ_c of τ.
    pub concordance: Option<f64>,
    /// wMAPE of τ.
    pub wmape: Option<f64>,
    /// Mean absolute error of τ.
    pub mae: Option<f64>,
    /// Root mean squared error of τ.
    pub rmse: Option<f64>,
    /// Largest absolute error of τ.
    pub max_abs_error: Option<f64>,
    /// PSNR of τ with peak 1, dB (`f64::INFINITY` when identical).
    pub psnr_db: Option<f64>,
    /// Fraction of rays whose occlusion flag agrees.
    pub occlusion_agreement: Option<f64>,
    /// F1 of the occlusion flag (1 when neither series has an occluded ray).
    pub occlusion_f1: Option<f64>,
}

impl Scores {
    /// The scores of `forecast` τ against `actual` τ. Errors only for inputs that are not
    /// comparable at all: different lengths, a non-finite value.
    pub fn of(actual: &[f64], forecast: &[f64]) -> Result<Self, MetricError> {
        if actual.is_empty() && forecast.is_empty() {
            return Ok(Self::default());
        }
        check(actual, forecast)?;
        Ok(Scores {
            count: actual.len(),
            concordance: Some(concordance(actual, forecast)?),
            wmape: match wmape(actual, forecast) {
                Ok(w) => Some(w),
                Err(MetricError::ZeroActualSum) => None,
                Err(e) => return Err(e),
            },
            mae: Some(mae(actual, forecast)?),
            rmse: Some(rmse(actual, forecast)?),
            max_abs_error: Some(max_abs_error(actual, forecast)?),
            psnr_db: Some(psnr(actual, forecast, 1.0)?),
            occlusion_agreement: None,
            occlusion_f1: None,
        })
    }

    /// The same scores with the occlusion flags' agreement and F1 (the two series must have
    /// the scores' length).
    pub fn with_occlusion(
        mut self,
        actual: &[bool],
        forecast: &[bool],
    ) -> Result<Self, MetricError> {
        if actual.len() != forecast.len() || actual.len() != self.count {
            return Err(MetricError::LengthMismatch {
                actual: actual.len(),
                forecast: forecast.len(),
            });
        }
        if self.count == 0 {
            return Ok(self);
        }
        let (mut tp, mut fp, mut fneg, mut right) = (0usize, 0usize, 0usize, 0usize);
        for (&a, &f) in actual.iter().zip(forecast) {
            right += (a == f) as usize;
            tp += (a && f) as usize;
            fp += (!a && f) as usize;
            fneg += (a && !f) as usize;
        }
        self.occlusion_agreement = Some(right as f64 / self.count as f64);
        self.occlusion_f1 = Some(if tp == 0 && fp == 0 && fneg == 0 {
            1.0
        } else {
            2.0 * tp as f64 / (2 * tp + fp + fneg) as f64
        });
        Ok(self)
    }
}

/// Markdown tables, the one writer every report's tables go through.
pub mod table {
    /// A table: a header and rows of cells.
    #[derive(Debug, Clone, Default)]
    pub struct Table {
        header: Vec<String>,
        rows: Vec<Vec<String>>,
    }

    impl Table {
        /// A table with these column titles.
        pub fn new(header: &[&str]) -> Self {
            Self {
                header: header.iter().map(|h| h.to_string()).collect(),
                rows: Vec::new(),
            }
        }

        /// Appends a row (padded or cut to the header's width).
        pub fn row(&mut self, mut cells: Vec<String>) -> &mut Self {
            cells.resize(self.header.len(), String::new());
            self.rows.push(cells);
            self
        }

        /// The table as GitHub Markdown, one line per row, `|` in cells escaped.
        pub fn markdown(&self) -> String {
            let line = |cells: &[String]| {
                let cells: Vec<String> = cells.iter().map(|c| c.replace('|', "\\|")).collect();
                format!("| {} |\n", cells.join(" | "))
            };
            let mut out = line(&self.header);
            out.push_str(&line(&vec!["---".to_owned(); self.header.len()]));
            for r in &self.rows {
                out.push_str(&line(r));
            }
            out
        }
    }

    /// A number with `digits` decimals, or `—` when it is undefined.
    pub fn number(value: Option<f64>, digits: usize) -> String {
        match value {
            Some(v) if v.is_infinite() => "∞".to_owned(),
            Some(v) => format!("{v:.digits$}"),
            None => "—".to_owned(),
        }
    }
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
        let s = Scores::of(&[0.0, 0.0], &[0.0, 0.1]).unwrap();
        assert_eq!(s.wmape, None);
        assert_eq!(Scores::of(&[], &[]).unwrap(), Scores::default());
    }

    #[test]
    fn scores_hold_every_measure_and_the_occlusion_counts() {
        let s = Scores::of(&[1.0, 2.0, 3.0, 4.0], &[1.5, 2.0, 2.0, 5.0])
            .unwrap()
            .with_occlusion(&[true, true, false, false], &[true, false, true, false])
            .unwrap();
        assert_eq!(s.count, 4);
        assert!((s.wmape.unwrap() - 0.25).abs() < 1e-15);
        assert_eq!(s.max_abs_error, Some(1.0));
        // One of each: tp 1, fn 1, fp 1, tn 1 → agreement 0.5, F1 2/(2 + 1 + 1).
        assert_eq!(s.occlusion_agreement, Some(0.5));
        assert_eq!(s.occlusion_f1, Some(0.5));
        assert!(
            Scores::of(&[1.0], &[1.0])
                .unwrap()
                .with_occlusion(&[true], &[])
                .is_err()
        );
    }

    #[test]
    fn tables_are_markdown_with_undefined_cells_marked() {
        let mut t = table::Table::new(&["a", "b"]);
        t.row(vec!["x|y".into(), table::number(None, 3)]);
        t.row(vec![table::number(Some(0.12345), 3)]);
        assert_eq!(
            t.markdown(),
            "| a | b |\n| --- | --- |\n| x\\|y | — |\n| 0.123 |  |\n"
        );
    }

    #[test]
    fn compensated_sum_is_exact_where_naive_is_not() {
        let values = [1e16, 1.0, -1e16, 1.0];
        assert_eq!(sum(values), 2.0);
        assert_ne!(values.iter().sum::<f64>(), 2.0);
    }
}
