//! Percentiles and sample summaries for the figures the CLI prints (one rule everywhere: the sample
//! at rank round((n - 1) p) of the sorted samples).

use serde_json::{Value, json};

/// The `p` quantile of `sorted` (ascending); None when empty.
pub fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    let last = sorted.len().checked_sub(1)?;
    sorted.get(((last as f64) * p).round() as usize).copied()
}

/// `{samples, mean, p50, p95, p99, max}` of `v` (null figures when empty).
pub fn summary(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    let mean = (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    json!({
        "samples": v.len(),
        "mean": mean,
        "p50": percentile(&v, 0.5),
        "p95": percentile(&v, 0.95),
        "p99": percentile(&v, 0.99),
        "max": v.last(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_take_the_nearest_rank() {
        let v: Vec<f64> = (0..=100).map(f64::from).collect();
        assert_eq!((percentile(&v, 0.5), percentile(&v, 0.99)), (Some(50.0), Some(99.0)));
        assert_eq!(percentile(&[], 0.5), None);
        let s = summary(vec![3.0, 1.0, 2.0]);
        assert_eq!((s["samples"].as_u64(), s["mean"].as_f64(), s["max"].as_f64()), (Some(3), Some(2.0), Some(3.0)));
        assert!(summary(vec![])["p99"].is_null());
    }
}
