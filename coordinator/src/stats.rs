//! Statistics for comparing groups of runs (docs/spec/EXPERIMENTS.md §7.5): the two-sided Welch
//! t-test with Welch–Satterthwaite degrees of freedom, Holm–Bonferroni adjustment across
//! the comparisons of one report, Hedges' g, and the 95 % confidence interval of the
//! difference of means. Pure functions, no I/O. Degenerate inputs give
//! [`Undefined`] with the reason — never a panic, never a silent NaN.

use serde::Serialize;
use statrs::distribution::{ContinuousCDF, StudentsT};

/// Why a statistic cannot be computed.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, thiserror::Error)]
#[error("undefined: {0}")]
pub struct Undefined(pub String);

/// The result of one Welch test of `a` against `b`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Welch {
    pub n_a: usize,
    pub n_b: usize,
    pub mean_a: f64,
    pub mean_b: f64,
    /// The groups' sample sds (ddof = 1).
    pub sd_a: f64,
    pub sd_b: f64,
    /// mean_a − mean_b
    pub diff: f64,
    pub t: f64,
    pub df: f64,
    /// Two-sided.
    pub p: f64,
    /// 95 % confidence interval of `diff` (Welch's standard error and df).
    pub ci95: (f64, f64),
    /// Hedges' g (pooled sd, small-sample corrected); undefined when the pooled sd is 0.
    pub hedges_g: Result<f64, Undefined>,
}

impl Welch {
    /// The one-sided p-value for `mean_a > mean_b` (scipy's `alternative='greater'`): half
    /// the two-sided p where t is positive, one minus that half where it is not.
    pub fn p_greater(&self) -> f64 {
        if self.t > 0.0 {
            self.p / 2.0
        } else {
            1.0 - self.p / 2.0
        }
    }
}

pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample variance (ddof = 1).
pub fn variance(x: &[f64]) -> f64 {
    let m = mean(x);
    x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (x.len() as f64 - 1.0)
}

fn check(a: &[f64], b: &[f64]) -> Result<(), Undefined> {
    for (name, x) in [("a", a), ("b", b)] {
        if x.len() < 2 {
            return Err(Undefined(format!(
                "group {name} has n = {} (a t-test needs n ≥ 2 in each group)",
                x.len()
            )));
        }
        if let Some(v) = x.iter().find(|v| !v.is_finite()) {
            return Err(Undefined(format!(
                "group {name} holds a non-finite value ({v})"
            )));
        }
    }
    Ok(())
}

/// Hedges' g of `a` against `b`.
pub fn hedges_g(a: &[f64], b: &[f64]) -> Result<f64, Undefined> {
    check(a, b)?;
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let pooled = (((na - 1.0) * variance(a) + (nb - 1.0) * variance(b)) / (na + nb - 2.0)).sqrt();
    if pooled == 0.0 {
        return Err(Undefined("both groups are constant (pooled sd 0)".into()));
    }
    let d = (mean(a) - mean(b)) / pooled;
    let j = 1.0 - 3.0 / (4.0 * (na + nb) - 9.0);
    Ok(j * d)
}

/// The approximate 95 % interval of Hedges' g for groups of `n_a` and `n_b` (Hedges & Olkin
/// 1985: se² = (n_a + n_b) / (n_a n_b) + g² / (2 (n_a + n_b))).
pub fn hedges_g_ci(g: f64, n_a: usize, n_b: usize) -> (f64, f64) {
    let (na, nb) = (n_a as f64, n_b as f64);
    let se = ((na + nb) / (na * nb) + g * g / (2.0 * (na + nb))).sqrt();
    (
        g - 1.959_963_984_540_054 * se,
        g + 1.959_963_984_540_054 * se,
    )
}

/// One-sample t-test of `x` against the value `mu`: (t, df, two-sided p, one-sided p for
/// mean > mu).
pub fn one_sample(x: &[f64], mu: f64) -> Result<(f64, f64, f64, f64), Undefined> {
    if x.len() < 2 {
        return Err(Undefined(format!("n = {} (a t-test needs n ≥ 2)", x.len())));
    }
    let v = variance(x);
    if v.is_nan() || v <= 0.0 {
        return Err(Undefined("zero variance".into()));
    }
    let df = x.len() as f64 - 1.0;
    let t = (mean(x) - mu) / (v / x.len() as f64).sqrt();
    let dist = StudentsT::new(0.0, 1.0, df)
        .map_err(|e| Undefined(format!("Student t with df = {df}: {e}")))?;
    Ok((t, df, (2.0 * dist.sf(t.abs())).min(1.0), dist.sf(t)))
}

/// The two-sided Welch t-test of `a` against `b` (as `scipy.stats.ttest_ind(a, b,
/// equal_var=False)`).
pub fn welch(a: &[f64], b: &[f64]) -> Result<Welch, Undefined> {
    check(a, b)?;
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (va, vb) = (variance(a) / na, variance(b) / nb);
    let se2 = va + vb;
    if se2 == 0.0 {
        return Err(Undefined(
            "both groups have zero variance (every value within a group is the same)".into(),
        ));
    }
    let (ma, mb) = (mean(a), mean(b));
    let diff = ma - mb;
    let se = se2.sqrt();
    let t = diff / se;
    let df = se2 * se2 / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    let dist = StudentsT::new(0.0, 1.0, df)
        .map_err(|e| Undefined(format!("Student t with df = {df}: {e}")))?;
    let p = (2.0 * dist.sf(t.abs())).min(1.0);
    let q = dist.inverse_cdf(0.975);
    Ok(Welch {
        n_a: a.len(),
        n_b: b.len(),
        mean_a: ma,
        mean_b: mb,
        sd_a: variance(a).sqrt(),
        sd_b: variance(b).sqrt(),
        diff,
        t,
        df,
        p,
        ci95: (diff - q * se, diff + q * se),
        hedges_g: hedges_g(a, b),
    })
}

/// Holm–Bonferroni adjusted p-values, in the input's order. Undefined tests (`None`) stay
/// undefined and do not count towards the number of comparisons.
pub fn holm(p: &[Option<f64>]) -> Vec<Option<f64>> {
    let mut idx: Vec<usize> = (0..p.len()).filter(|&i| p[i].is_some()).collect();
    idx.sort_by(|&i, &j| p[i].unwrap().total_cmp(&p[j].unwrap()));
    let m = idx.len();
    let mut out = vec![None; p.len()];
    let mut running: f64 = 0.0;
    for (rank, &i) in idx.iter().enumerate() {
        let adj = ((m - rank) as f64 * p[i].unwrap()).min(1.0);
        running = running.max(adj);
        out[i] = Some(running);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize)]
    struct Case {
        name: String,
        a: Vec<f64>,
        b: Vec<f64>,
        t: Option<f64>,
        df: Option<f64>,
        p: Option<f64>,
    }
    #[derive(serde::Deserialize)]
    struct Cases {
        cases: Vec<Case>,
    }

    fn close(x: f64, y: f64, what: &str, name: &str) {
        let tol = 1e-9 * y.abs().max(1.0);
        assert!((x - y).abs() <= tol, "{name}: {what} = {x}, scipy {y}");
    }

    #[test]
    fn welch_matches_scipy_on_every_fixture_case() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/welch_cases.json");
        let cases: Cases = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert!(cases.cases.len() >= 10);
        for c in &cases.cases {
            match (welch(&c.a, &c.b), c.t) {
                (Ok(w), Some(t)) => {
                    close(w.t, t, "t", &c.name);
                    close(w.df, c.df.unwrap(), "df", &c.name);
                    // p to 1e-9 absolute, and relatively where it is tiny.
                    let p = c.p.unwrap();
                    assert!(
                        (w.p - p).abs() <= 1e-9,
                        "{}: p = {}, scipy {p}",
                        c.name,
                        w.p
                    );
                    assert!(
                        (w.p - p).abs() <= 1e-6 * p,
                        "{}: p = {}, scipy {p}",
                        c.name,
                        w.p
                    );
                }
                (Err(_), None) => {}
                (got, want) => panic!("{}: got {got:?}, scipy {want:?}", c.name),
            }
            // The one-sided p of either direction, from the same t and df: the two add
            // to 1, and the direction the difference points has the smaller.
            if let (Ok(w), Ok(s)) = (welch(&c.a, &c.b), welch(&c.b, &c.a)) {
                let (g, l) = (w.p_greater(), s.p_greater());
                assert!((g + l - 1.0).abs() < 1e-12, "{}: {g} + {l}", c.name);
                assert!(
                    (w.diff > 0.0) == (g < l) || w.diff == 0.0,
                    "{}: diff {} with p_greater {g}",
                    c.name,
                    w.diff
                );
                assert!((g.min(l) - w.p / 2.0).abs() < 1e-15, "{}", c.name);
            }
        }
    }

    #[test]
    fn degenerate_inputs_are_undefined_with_a_reason() {
        let e = welch(&[0.5], &[0.1, 0.2]).unwrap_err();
        assert!(e.0.contains("group a has n = 1"), "{e}");
        let e = welch(&[0.1, 0.2], &[]).unwrap_err();
        assert!(e.0.contains("group b has n = 0"), "{e}");
        let e = welch(&[0.3, 0.3, 0.3], &[0.7, 0.7]).unwrap_err();
        assert!(e.0.contains("zero variance"), "{e}");
        let e = welch(&[0.3, f64::NAN], &[0.7, 0.8]).unwrap_err();
        assert!(e.0.contains("non-finite"), "{e}");
        // One constant group is fine for Welch, and for g when the other varies.
        let w = welch(&[0.3, 0.3, 0.3], &[0.1, 0.2, 0.4]).unwrap();
        assert!(w.p.is_finite() && w.hedges_g.is_ok());
    }

    #[test]
    fn interval_and_effect_size() {
        let a = [0.90, 0.89, 0.85, 0.97, 0.90];
        let b = [0.81, 0.81, 0.83, 0.79, 0.78];
        let w = welch(&a, &b).unwrap();
        assert!(w.ci95.0 < w.diff && w.diff < w.ci95.1);
        assert!(
            w.ci95.0 > 0.0,
            "a clear difference excludes 0: {:?}",
            w.ci95
        );
        // Hedges' g by hand: pooled sd, J = 1 − 3 / (4 (n_a + n_b) − 9).
        let pooled = ((4.0 * variance(&a) + 4.0 * variance(&b)) / 8.0).sqrt();
        let g = (1.0 - 3.0 / 31.0) * (mean(&a) - mean(&b)) / pooled;
        assert!((w.hedges_g.unwrap() - g).abs() < 1e-12);
        // Swapping the groups flips t, the difference and g, not p.
        let s = welch(&b, &a).unwrap();
        assert_eq!(s.p, w.p);
        assert!((s.t + w.t).abs() < 1e-12);
    }

    #[test]
    fn one_sample_and_the_interval_of_g_by_hand() {
        // x = [1, 2, 3], mu = 1: mean 2, sd 1, t = 1 / (1/√3) = √3, df 2; scipy
        // ttest_1samp gives p = 0.2254033307585166.
        let (t, df, p, p_up) = one_sample(&[1.0, 2.0, 3.0], 1.0).unwrap();
        assert!((t - 3f64.sqrt()).abs() < 1e-12 && df == 2.0);
        assert!((p - 0.225_403_330_758_516_6).abs() < 1e-9, "{p}");
        assert!((p_up - p / 2.0).abs() < 1e-12);
        assert!(one_sample(&[0.2], 0.1).is_err());
        assert!(one_sample(&[0.2, 0.2], 0.1).is_err());
        // g = 1 at n = 10 + 10: se = √(0.2 + 1/40) = 0.4743; interval 1 ± 0.9297.
        let (lo, hi) = hedges_g_ci(1.0, 10, 10);
        assert!(
            (lo - 0.070_3).abs() < 1e-3 && (hi - 1.929_7).abs() < 1e-3,
            "{lo} {hi}"
        );
    }

    #[test]
    fn holm_adjusts_in_order_and_keeps_monotonicity() {
        let adj = holm(&[Some(0.01), Some(0.04), None, Some(0.03), Some(0.005)]);
        // Sorted: 0.005 ×4 = 0.02, 0.01 ×3 = 0.03, 0.03 ×2 = 0.06, 0.04 ×1 = 0.04 → 0.06.
        let want = [Some(0.03), Some(0.06), None, Some(0.06), Some(0.02)];
        for (g, w) in adj.iter().zip(want) {
            match (g, w) {
                (Some(g), Some(w)) => assert!((g - w).abs() < 1e-15, "{adj:?}"),
                (None, None) => {}
                _ => panic!("{adj:?}"),
            }
        }
        assert_eq!(holm(&[Some(0.6), Some(0.9)]), vec![Some(1.0), Some(1.0)]);
        assert_eq!(holm(&[]), Vec::<Option<f64>>::new());
    }
}
