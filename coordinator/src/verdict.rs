//! From a test to a decision a reader can act on. Pure: unit-tested on constructed data.
//!
//! A comparison the paper makes (A against B, with the direction it found and, where it
//! gives one, the size) is *reproduced* (same direction, Holm-adjusted p < α), *opposite*
//! (the other direction, p < α), *not significant* — with the power this n had to detect
//! the paper's effect and the n per group that 80 % power would need at the observed sd —
//! or *not testable* (n < 2, zero variance). A pairwise test without a claim is *A > B* or
//! *A < B* (p < α), not significant, or not testable. The power figures use the two-sample
//! t-test's noncentral t, approximated by a shifted central t (Cohen 1988's tables to
//! ±0.01 for n ≥ 5), with the unequal-variance standard error the Welch test uses.

use crate::stats::{Undefined, Welch};
use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

/// What the paper found for A against B.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Claim {
    /// `true`: the paper found A > B.
    pub a_greater: bool,
    /// The paper's A − B in F1, where it reports one.
    pub effect: Option<f64>,
}

/// The decision on one test.
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// The paper's direction, significant.
    Reproduced,
    /// The other direction, significant.
    Opposite,
    /// No claim: significant, in this direction.
    Significant { a_greater: bool },
    /// Not significant at α.
    NotSignificant(Power),
    /// No test is possible on these data (the reason).
    NotTestable(String),
}

/// How much a non-significant test could have seen.
#[derive(Clone, Debug, PartialEq)]
pub struct Power {
    /// The difference the power is for, A − B, and whether it is the paper's.
    pub effect: f64,
    pub effect_is_papers: bool,
    /// The power this test had to detect `effect` at α (two-sided).
    pub power: f64,
    /// Runs per group that 80 % power would need at the observed sd (`None`: no effect to
    /// detect, or no variance observed).
    pub n_for_80: Option<usize>,
}

impl Verdict {
    /// One word or phrase, as the report's tables show it.
    pub fn word(&self) -> String {
        match self {
            Verdict::Reproduced => "reproduced".into(),
            Verdict::Opposite => "opposite".into(),
            Verdict::Significant { a_greater: true } => "A > B".into(),
            Verdict::Significant { a_greater: false } => "A < B".into(),
            Verdict::NotSignificant(_) => "not significant".into(),
            Verdict::NotTestable(_) => "not testable".into(),
        }
    }

    /// The phrase with its figures: the power and the n it would take, or why no test.
    pub fn explained(&self) -> String {
        match self {
            Verdict::NotSignificant(p) => {
                let whose = if p.effect_is_papers {
                    "the paper's"
                } else {
                    "the observed"
                };
                let n = match p.n_for_80 {
                    Some(n) => format!("; 80 % power needs n ≈ {n} per group at the observed sd"),
                    None => String::new(),
                };
                format!(
                    "not significant (power {:.2} to detect {whose} {:+.3}{n})",
                    p.power, p.effect
                )
            }
            Verdict::NotTestable(why) => format!("not testable ({why})"),
            other => other.word(),
        }
    }
}

/// A significance level from the command line, checked (`--alpha`).
pub fn check_alpha(alpha: f64) -> Result<f64, String> {
    if alpha > 0.0 && alpha < 1.0 {
        Ok(alpha)
    } else {
        Err(format!(
            "--alpha {alpha}: must lie strictly between 0 and 1"
        ))
    }
}

/// Decides on Welch test `w` (A against B) with Holm-adjusted `p_adj`, at level `alpha`.
pub fn judge(
    w: &Result<Welch, Undefined>,
    p_adj: Option<f64>,
    claim: Option<Claim>,
    alpha: f64,
) -> Verdict {
    let w = match w {
        Ok(w) => w,
        Err(e) => return Verdict::NotTestable(e.0.clone()),
    };
    let p = p_adj.unwrap_or(w.p);
    let a_greater = w.diff > 0.0;
    if p < alpha {
        return match claim {
            Some(c) if c.a_greater == a_greater => Verdict::Reproduced,
            Some(_) => Verdict::Opposite,
            None => Verdict::Significant { a_greater },
        };
    }
    let (sd_a, sd_b) = (w.sd_a, w.sd_b);
    let (effect, effect_is_papers) = match claim.and_then(|c| c.effect) {
        Some(e) => (e, true),
        None => (w.diff, false),
    };
    Verdict::NotSignificant(Power {
        effect,
        effect_is_papers,
        power: power(effect, sd_a, sd_b, w.n_a, w.n_b, alpha),
        n_for_80: n_for_power(
            effect,
            ((sd_a * sd_a + sd_b * sd_b) / 2.0).sqrt(),
            alpha,
            0.8,
        ),
    })
}

/// Power of the two-sided two-sample t-test at level `alpha` to detect a true difference
/// `delta` with group sds `sd_a`, `sd_b` and sizes `n_a`, `n_b` (Welch's standard error and
/// degrees of freedom).
pub fn power(delta: f64, sd_a: f64, sd_b: f64, n_a: usize, n_b: usize, alpha: f64) -> f64 {
    let (na, nb) = (n_a as f64, n_b as f64);
    let (va, vb) = (sd_a * sd_a / na, sd_b * sd_b / nb);
    let se = (va + vb).sqrt();
    if se.is_nan() || se <= 0.0 || n_a < 2 || n_b < 2 {
        return f64::NAN;
    }
    let df = (va + vb).powi(2) / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    let Ok(t) = StudentsT::new(0.0, 1.0, df) else {
        return f64::NAN;
    };
    let crit = t.inverse_cdf(1.0 - alpha / 2.0);
    let ncp = delta.abs() / se;
    // P(T' > crit) + P(T' < −crit), T' ≈ T + ncp.
    (1.0 - t.cdf(crit - ncp)) + t.cdf(-crit - ncp)
}

/// Runs per group (equal groups) for power `target` at level `alpha` to detect `delta` at
/// common sd `sd`; `None` without an effect or a spread. Starts from the normal
/// approximation and steps n up until the t-based power reaches the target.
pub fn n_for_power(delta: f64, sd: f64, alpha: f64, target: f64) -> Option<usize> {
    if !(delta.abs() > 0.0 && sd > 0.0 && delta.is_finite() && sd.is_finite()) {
        return None;
    }
    let z = Normal::new(0.0, 1.0).expect("standard normal");
    let zs = z.inverse_cdf(1.0 - alpha / 2.0) + z.inverse_cdf(target);
    let start = (2.0 * (zs * sd / delta).powi(2)).ceil();
    // Beyond ten million runs a group the answer is "not on any budget".
    if !(start.is_finite() && start < 1e7) {
        return None;
    }
    let first = (start as usize).max(2);
    // The normal approximation is a little low for small n: step up.
    (first..first + 10_000).find(|&n| power(delta, sd, sd, n, n, alpha) >= target)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::welch;

    /// Per-group n for 80 % power, two-sided α = 0.05, at d = 0.2, 0.5, 0.8: 394, 64, 26
    /// (G*Power 3's exact noncentral t; Cohen 1988, table 2.4.1, gives 393, 64, 26 from the
    /// normal approximation).
    #[test]
    fn n_for_80_percent_power_matches_published_values() {
        for (d, want) in [(0.2, 394), (0.5, 64), (0.8, 26)] {
            let n = n_for_power(d, 1.0, 0.05, 0.8).unwrap();
            assert_eq!(n, want, "d = {d}");
        }
        assert_eq!(n_for_power(0.0, 1.0, 0.05, 0.8), None);
        assert_eq!(n_for_power(0.1, 0.0, 0.05, 0.8), None);
    }

    /// Power at d = 0.5, α = 0.05: 0.80 with n = 64 per group, 0.34 with n = 20 (Cohen
    /// 1988, table 2.3.5; G*Power 0.801 and 0.338).
    #[test]
    fn power_matches_published_values() {
        let p = power(0.5, 1.0, 1.0, 64, 64, 0.05);
        assert!((p - 0.80).abs() < 0.01, "{p}");
        let p = power(0.5, 1.0, 1.0, 20, 20, 0.05);
        assert!((p - 0.34).abs() < 0.015, "{p}");
        // No effect: the power is α.
        let p = power(0.0, 1.0, 1.0, 30, 30, 0.05);
        assert!((p - 0.05).abs() < 1e-9, "{p}");
    }

    #[test]
    fn each_verdict_on_constructed_data() {
        let a = [0.90, 0.89, 0.85, 0.97, 0.90];
        let b = [0.81, 0.81, 0.83, 0.79, 0.78];
        let w = welch(&a, &b);
        let p = w.as_ref().unwrap().p;
        assert!(p < 0.01);
        let claim = |a_greater| {
            Some(Claim {
                a_greater,
                effect: Some(0.09),
            })
        };
        assert_eq!(judge(&w, Some(p), claim(true), 0.05), Verdict::Reproduced);
        assert_eq!(judge(&w, Some(p), claim(false), 0.05), Verdict::Opposite);
        assert_eq!(
            judge(&w, Some(p), None, 0.05),
            Verdict::Significant { a_greater: true }
        );
        // Holm's adjustment can take the same test over α.
        match judge(&w, Some(0.2), claim(true), 0.05) {
            Verdict::NotSignificant(pw) => {
                assert!(pw.effect_is_papers && pw.effect == 0.09);
                assert!(pw.power > 0.5, "{pw:?}");
                assert!(pw.n_for_80.is_some());
            }
            v => panic!("{v:?}"),
        }
        // Two runs a side that overlap: not significant, little power for the paper's
        // effect, and the n it would take.
        let w = welch(&[0.30, 0.36], &[0.33, 0.28]);
        match judge(&w, None, claim(true), 0.05) {
            Verdict::NotSignificant(pw) => {
                assert!(pw.power < 0.5, "{pw:?}");
                let n = pw.n_for_80.unwrap();
                // By hand: sd ≈ 0.0354 both, δ = 0.09 → d ≈ 2.5 → n = 4 per group (table).
                assert!((3..=5).contains(&n), "{n}");
                let text = judge(&w, None, claim(true), 0.05).explained();
                assert!(text.starts_with("not significant (power 0."), "{text}");
                assert!(text.contains("the paper's +0.090"), "{text}");
            }
            v => panic!("{v:?}"),
        }
        // No claim: the power is for the observed difference.
        match judge(&w, None, None, 0.05) {
            Verdict::NotSignificant(pw) => assert!(!pw.effect_is_papers),
            v => panic!("{v:?}"),
        }
        // n = 1, or no variance: not testable, with the reason.
        let v = judge(&welch(&[0.3], &[0.2, 0.4]), None, claim(true), 0.05);
        assert!(
            matches!(&v, Verdict::NotTestable(r) if r.contains("n = 1")),
            "{v:?}"
        );
        assert!(v.explained().starts_with("not testable (group a has n = 1"));
        let v = judge(&welch(&[0.3, 0.3], &[0.2, 0.2]), None, None, 0.05);
        assert!(matches!(&v, Verdict::NotTestable(r) if r.contains("zero variance")));
    }
}
