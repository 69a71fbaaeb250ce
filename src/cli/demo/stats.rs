//! The demo's statistics over seeds: mean and spread per arm, and paired differences between
//! arms with a 95 % interval. Each seed trains every arm on the same scenes from the same
//! initialisation, so the difference of two arms on one seed is one paired sample; the seeds'
//! own spread (a hard scene set moves every arm alike) cancels in it.

use serde::Serialize;

/// mean +- sample standard deviation (0 with one value).
#[derive(Serialize)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    pub values: Vec<f64>,
}

pub fn spread(values: Vec<f64>) -> Spread {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 { values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    Spread { mean, std: var.sqrt(), values }
}

/// Student's t quantile at 0.975 for `df` degrees of freedom (a two-sided 95 % interval).
pub fn t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => TABLE[df - 1],
        // Within 0.03 of the exact quantile from 31 on, and 1.96 in the limit.
        _ => 1.96 + 2.4 / df as f64,
    }
}

/// a - b per seed: the mean difference and its 95 % t interval (None with one seed).
#[derive(Clone, Debug, Serialize)]
pub struct Paired {
    pub mean: f64,
    pub interval: Option<(f64, f64)>,
    pub values: Vec<f64>,
}

impl Paired {
    pub fn of(a: &[f64], b: &[f64]) -> Paired {
        assert_eq!(a.len(), b.len(), "paired differences need a value per seed of each arm");
        let values: Vec<f64> = a.iter().zip(b).map(|(a, b)| a - b).collect();
        let s = spread(values.clone());
        let n = values.len();
        let interval = (n > 1).then(|| {
            let half = t_975(n - 1) * s.std / (n as f64).sqrt();
            (s.mean - half, s.mean + half)
        });
        Paired { mean: s.mean, interval, values }
    }

    /// What the interval says of arm a against arm b, for a figure where lower is better or not.
    pub fn verdict(&self, lower_is_better: bool) -> &'static str {
        match self.interval {
            None => "one seed: no interval",
            Some((lo, _)) if lo > 0.0 => {
                if lower_is_better {
                    "worse"
                } else {
                    "better"
                }
            }
            Some((_, hi)) if hi < 0.0 => {
                if lower_is_better {
                    "better"
                } else {
                    "worse"
                }
            }
            Some(_) => "no difference at 95 %",
        }
    }

    /// "-0.004 [-0.010, +0.002]" with `d` decimals.
    pub fn cell(&self, d: usize) -> String {
        match self.interval {
            Some((lo, hi)) => format!("{:+.d$} [{lo:+.d$}, {hi:+.d$}]", self.mean),
            None => format!("{:+.d$}", self.mean),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_t_quantiles_are_student_s() {
        // scipy.stats.t.ppf(0.975, df) for df 1, 2, 4, 30, 60, 1000.
        for (df, want) in [(1, 12.7062), (2, 4.3027), (4, 2.7764), (30, 2.0423), (60, 2.0003), (1000, 1.9623)] {
            assert!((t_975(df) - want).abs() < 0.03, "df {df}: {} vs {want}", t_975(df));
        }
    }

    #[test]
    fn a_paired_difference_has_the_t_interval_and_says_which_arm_is_better() {
        let p = Paired::of(&[1.0, 2.0, 3.0], &[0.0, 0.0, 0.0]);
        let half = 4.303 / 3f64.sqrt();
        assert_eq!(p.mean, 2.0);
        let (lo, hi) = p.interval.unwrap();
        assert!((lo - (2.0 - half)).abs() < 1e-12 && (hi - (2.0 + half)).abs() < 1e-12, "{p:?}");
        assert_eq!(p.verdict(true), "no difference at 95 %");
        // The same offset on every seed is certain however large the seeds' own spread.
        let p = Paired::of(&[0.30, 0.20, 0.25], &[0.31, 0.21, 0.26]);
        assert_eq!((p.verdict(true), p.verdict(false)), ("better", "worse"), "{p:?}");
        assert_eq!(Paired::of(&[0.5], &[0.4]).verdict(true), "one seed: no interval");
        assert_eq!(Paired::of(&[0.5], &[0.4]).cell(3), "+0.100");
    }
}
