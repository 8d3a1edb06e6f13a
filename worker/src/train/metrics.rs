//! Classification metrics with the reference's conventions (docs/spec/EXPERIMENTS.md §5, §6.2–§6.3):
//! precision is undefined (NaN, here `None`) when nothing is predicted positive, recall when
//! there is no positive, F1 when either is or when they sum to 0. A category's score is the
//! macro mean with undefined counted as 0; `f1_mean` ignores undefined values.

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Counts {
    pub tp: usize,
    pub fp: usize,
    pub tn: usize,
    pub fn_: usize,
}

impl Counts {
    pub fn add(&mut self, predicted: bool, label: bool) {
        match (predicted, label) {
            (true, true) => self.tp += 1,
            (true, false) => self.fp += 1,
            (false, false) => self.tn += 1,
            (false, true) => self.fn_ += 1,
        }
    }

    fn ratio(a: usize, b: usize) -> Option<f64> {
        (b > 0).then(|| a as f64 / b as f64)
    }

    pub fn accuracy(&self) -> Option<f64> {
        Self::ratio(self.tp + self.tn, self.tp + self.tn + self.fp + self.fn_)
    }

    pub fn precision(&self) -> Option<f64> {
        Self::ratio(self.tp, self.tp + self.fp)
    }

    pub fn recall(&self) -> Option<f64> {
        Self::ratio(self.tp, self.tp + self.fn_)
    }

    pub fn f1(&self) -> Option<f64> {
        let (p, r) = (self.precision()?, self.recall()?);
        (p + r > 0.0).then(|| 2.0 * p * r / (p + r))
    }
}

/// Mean with undefined values counted as 0 (0 for an empty list).
pub fn mean_nan_as_zero(values: &[Option<f64>]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.iter().map(|v| v.unwrap_or(0.0)).sum::<f64>() / values.len() as f64
}

/// Mean of the defined values; undefined if there are none.
pub fn nanmean(values: &[Option<f64>]) -> Option<f64> {
    let d: Vec<f64> = values.iter().flatten().copied().collect();
    (!d.is_empty()).then(|| d.iter().sum::<f64>() / d.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counts(tp: usize, fp: usize, tn: usize, fn_: usize) -> Counts {
        Counts { tp, fp, tn, fn_ }
    }

    #[test]
    fn nan_conventions() {
        // Predicts no positive: precision and F1 undefined.
        let c = counts(0, 0, 90, 10);
        assert_eq!(c.precision(), None);
        assert_eq!(c.f1(), None);
        assert_eq!(c.recall(), Some(0.0));
        assert_eq!(c.accuracy(), Some(0.9));
        // Predicts positives, all wrong: precision 0, recall 0, F1 undefined (p + r = 0).
        let c = counts(0, 5, 85, 10);
        assert_eq!(
            (c.precision(), c.recall(), c.f1()),
            (Some(0.0), Some(0.0), None)
        );
        // No positive in the data: recall undefined.
        assert_eq!(counts(0, 3, 97, 0).recall(), None);
        let c = counts(8, 2, 88, 2);
        assert!((c.f1().unwrap() - 0.8).abs() < 1e-12);
        assert_eq!(Counts::default().accuracy(), None);
    }

    #[test]
    fn aggregation_conventions() {
        let v = [Some(1.0), None, Some(0.5)];
        assert!(
            (mean_nan_as_zero(&v) - 0.5).abs() < 1e-12,
            "NaN counts as 0 in a category"
        );
        assert_eq!(nanmean(&v), Some(0.75), "f1_mean ignores NaN");
        assert_eq!(nanmean(&[None, None]), None);
        assert_eq!(mean_nan_as_zero(&[]), 0.0);
    }
}
