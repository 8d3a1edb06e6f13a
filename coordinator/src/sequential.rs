//! Group-sequential boundaries: how significant a test must be at each of several looks at
//! accumulating data (a comparison tested again after every round of seeds) for the chance
//! of ever rejecting a true null to stay at α. Pure numerics, no store.
//!
//! Two-sided symmetric tests with boundaries ±c_k on the standardised statistic Z_k, at
//! information fractions t_1 < … < t_K ≤ 1 (for two groups of n_a and n_b runs the
//! information is 1 / (1/n_a + 1/n_b)). Under H0, Z_k is a Brownian motion observed at the
//! information levels, so P(|Z_1| < c_1, …, |Z_{k−1}| < c_{k−1}, |Z_k| ≥ c_k) follows by
//! recursive numerical integration of the density of Z_k on the continuation region
//! (Armitage, McPherson & Rowe, "Repeated significance tests on accumulating data",
//! JRSS A 132, 1969; Jennison & Turnbull, *Group Sequential Methods with Applications to
//! Clinical Trials*, 2000, ch. 19). The boundaries come from an α-spending function (Lan &
//! DeMets, "Discrete sequential boundaries for clinical trials", Biometrika 70, 1983): at
//! look k the test spends α(t_k) − α(t_{k−1}), so looks may fall anywhere and their number
//! need not be fixed in advance; or from the classical Pocock and O'Brien–Fleming shapes for
//! equally spaced looks.

/// The standard normal density and distribution function.
fn phi(x: f64) -> f64 {
    (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

pub fn norm_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// The complementary error function (the Chebyshev fit of Numerical Recipes' `erfcc`:
/// relative error below 1.2e-7 everywhere, tails included, which keeps the boundaries'
/// error far below the 1e-3 of the published tables).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

/// Φ⁻¹(p) by bisection on [`norm_cdf`] (the precision the boundaries need, no more).
pub fn norm_quantile(p: f64) -> f64 {
    let (mut lo, mut hi) = (-40.0f64, 40.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if norm_cdf(mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// An α-spending function: the two-sided type I error spent by information fraction t.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Spending {
    /// O'Brien–Fleming type (Lan & DeMets 1983), each tail spending
    /// 2 − 2Φ(Φ⁻¹(1 − α/4) / √t) of its α/2: almost nothing early, nearly the whole α at
    /// the end (the convention of DeMets & Lan, Stat. Med. 13, 1994, Table I, and of
    /// gsDesign's `sfLDOF`).
    OBrienFleming,
    /// Pocock type (Lan & DeMets 1983): α · ln(1 + (e − 1) t).
    Pocock,
}

impl Spending {
    /// α spent (two-sided) by information fraction `t` of a test of level `alpha`.
    pub fn spent(self, alpha: f64, t: f64) -> f64 {
        let t = t.clamp(0.0, 1.0);
        if t == 0.0 {
            return 0.0;
        }
        match self {
            Spending::OBrienFleming => {
                let z = norm_quantile(1.0 - alpha / 4.0);
                2.0 * (2.0 - 2.0 * norm_cdf(z / t.sqrt()))
            }
            Spending::Pocock => alpha * (1.0 + (std::f64::consts::E - 1.0) * t).ln(),
        }
    }
}

/// Points of the integration grid across a continuation interval. Simpson's rule on 101
/// points keeps the published boundaries to 2e-4 (the tests) and a replay of many looks
/// fast; 401 points changed them by less than 1e-5 and cost 16 times as much.
const GRID: usize = 101;

/// The density of Z_k on the continuation region after looks at `info` with boundaries
/// `c` (both of length k), on a grid: (points, density values).
struct Density {
    z: Vec<f64>,
    f: Vec<f64>,
}

/// Simpson weights for `n` (odd) equally spaced points of step `h`.
fn simpson(n: usize, h: f64) -> Vec<f64> {
    (0..n)
        .map(|i| {
            let w = if i == 0 || i == n - 1 {
                1.0
            } else if i % 2 == 1 {
                4.0
            } else {
                2.0
            };
            w * h / 3.0
        })
        .collect()
}

fn first_density(c: f64) -> Density {
    let h = 2.0 * c / (GRID - 1) as f64;
    let z: Vec<f64> = (0..GRID).map(|i| -c + i as f64 * h).collect();
    let f = z.iter().map(|&x| phi(x)).collect();
    Density { z, f }
}

/// The density at look k (on (−c, c)) from the one at look k − 1, information going from
/// `i0` to `i1`.
fn next_density(prev: &Density, i0: f64, i1: f64, c: f64) -> Density {
    let d = i1 - i0;
    let h0 = prev.z[1] - prev.z[0];
    let w = simpson(prev.z.len(), h0);
    let h = 2.0 * c / (GRID - 1) as f64;
    let z: Vec<f64> = (0..GRID).map(|i| -c + i as f64 * h).collect();
    let f = z
        .iter()
        .map(|&x| {
            prev.z
                .iter()
                .zip(&prev.f)
                .zip(&w)
                .map(|((&u, &fu), &wu)| {
                    wu * fu * (i1 / d).sqrt() * phi((x * i1.sqrt() - u * i0.sqrt()) / d.sqrt())
                })
                .sum()
        })
        .collect();
    Density { z, f }
}

/// P(continue to look k − 1, then |Z_k| ≥ c), information `i0` → `i1`.
fn crossing(prev: &Density, i0: f64, i1: f64, c: f64) -> f64 {
    let d = i1 - i0;
    let w = simpson(prev.z.len(), prev.z[1] - prev.z[0]);
    prev.z
        .iter()
        .zip(&prev.f)
        .zip(&w)
        .map(|((&u, &fu), &wu)| {
            let m = u * i0.sqrt();
            let s = d.sqrt();
            let tails =
                norm_cdf((-c * i1.sqrt() - m) / s) + 1.0 - norm_cdf((c * i1.sqrt() - m) / s);
            wu * fu * tails
        })
        .sum()
}

/// The c in [0.5, 20] with `f(c) = target`, `f` decreasing in c.
fn solve(target: f64, f: impl Fn(f64) -> f64) -> f64 {
    let (mut lo, mut hi) = (0.5f64, 20.0f64);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if f(mid) > target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The boundaries c_1…c_K of a two-sided level-`alpha` test spending `spending` at the
/// information levels `info` (increasing; fractions of the maximum, or any scale: only the
/// ratios count, the last is taken as t = 1 unless `max_info` is larger).
pub fn spending_boundaries(
    alpha: f64,
    spending: Spending,
    info: &[f64],
    max_info: f64,
) -> Vec<f64> {
    assert!(!info.is_empty());
    let total = max_info.max(*info.last().expect("non-empty"));
    let fractions: Vec<f64> = info.iter().map(|i| i / total).collect();
    boundaries_at(alpha, spending, info, &fractions)
}

/// The boundaries at looks with information `info` (increasing, on any scale: it sets how
/// the statistics correlate) that spend `spending` by the fractions `fractions` (increasing,
/// ≤ 1). The two differ at a final look that comes before the planned maximum information:
/// it spends all that is left (fraction 1), as Lan & DeMets allow.
pub fn boundaries_at(alpha: f64, spending: Spending, info: &[f64], fractions: &[f64]) -> Vec<f64> {
    assert!(!info.is_empty() && info.windows(2).all(|w| w[0] < w[1]) && info[0] > 0.0);
    assert_eq!(info.len(), fractions.len());
    let mut c = Vec::with_capacity(info.len());
    let mut spent = 0.0;
    let mut dens: Option<Density> = None;
    for (k, &ik) in info.iter().enumerate() {
        let now = spending.spent(alpha, fractions[k]);
        let step = (now - spent).max(1e-15);
        spent = spent.max(now);
        let ck = match &dens {
            None => norm_quantile(1.0 - step / 2.0),
            Some(d) => solve(step, |x| crossing(d, info[k - 1], ik, x)),
        };
        dens = Some(match dens {
            None => first_density(ck),
            Some(d) => next_density(&d, info[k - 1], ik, ck),
        });
        c.push(ck);
    }
    c
}

/// The total chance of crossing boundaries `c` at information levels `info` under H0.
pub fn crossing_probability(c: &[f64], info: &[f64]) -> f64 {
    let mut p = 2.0 * (1.0 - norm_cdf(c[0]));
    let mut d = first_density(c[0]);
    for k in 1..c.len() {
        p += crossing(&d, info[k - 1], info[k], c[k]);
        d = next_density(&d, info[k - 1], info[k], c[k]);
    }
    p
}

/// The classical constant boundary of Pocock (1977) for `k` equally spaced looks: c at
/// every look.
pub fn pocock_constant(alpha: f64, k: usize) -> f64 {
    let info: Vec<f64> = (1..=k).map(|i| i as f64).collect();
    solve(alpha, |x| crossing_probability(&vec![x; k], &info))
}

/// The classical O'Brien & Fleming (1979) constant C for `k` equally spaced looks: the
/// boundary at look i is C √(k / i).
pub fn obrien_fleming_constant(alpha: f64, k: usize) -> f64 {
    let info: Vec<f64> = (1..=k).map(|i| i as f64).collect();
    solve(alpha, |x| {
        let c: Vec<f64> = (1..=k).map(|i| x * (k as f64 / i as f64).sqrt()).collect();
        crossing_probability(&c, &info)
    })
}

/// The nominal two-sided p-value a look's boundary corresponds to: a test at that look
/// rejects when its p-value is at most this.
pub fn nominal_p(c: f64) -> f64 {
    2.0 * (1.0 - norm_cdf(c))
}

/// The |z| a two-sided p-value stands for: Φ⁻¹(1 − p/2), found in the lower tail so that a
/// tiny p keeps its size (1 − p/2 would round to 1).
pub fn z_of_p(p: f64) -> f64 {
    -norm_quantile((p / 2.0).clamp(f64::MIN_POSITIVE, 0.5))
}

/// Conditional power under the current trend (stochastic curtailment: Lan, Simon & Halperin,
/// Commun. Statist. C 1, 1982; the B-value form of Lan & Wittes, Biometrics 44, 1988): the
/// chance that the test at the planned end (information fraction 1) crosses the critical
/// value `c`, in the direction seen so far, if the effect stays at the size estimated now,
/// given |z| at information fraction `t` in (0, 1). With B(t) = z√t and the drift estimated
/// as θ̂ = B(t)/t, B(1) − B(t) ~ N(θ̂(1 − t), 1 − t), so
/// CP = 1 − Φ((c − z/√t) / √(1 − t)). At `t` ≥ 1 no look is left: 1 if z ≥ c, else 0.
pub fn conditional_power(z: f64, t: f64, c: f64) -> f64 {
    if t >= 1.0 {
        return if z >= c { 1.0 } else { 0.0 };
    }
    let t = t.max(f64::MIN_POSITIVE);
    1.0 - norm_cdf((c - z / t.sqrt()) / (1.0 - t).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values from the closed form evaluated independently (Python's `math.erf` and
    /// `statistics.NormalDist`, c = Φ⁻¹(0.975)), and the identity CP = ½ where the trend
    /// extrapolates exactly onto the boundary (z/√t = c).
    #[test]
    fn conditional_power_matches_the_closed_form() {
        let c = norm_quantile(0.975);
        let cases = [
            (1.0, 0.5, 0.220_114_180),
            (0.5, 0.15, 0.234_042_213),
            (2.0, 0.25, 0.990_754_354),
            (0.0, 0.3, 0.009_574_822),
            (1.5, 0.8, 0.263_493_295),
        ];
        for (z, t, want) in cases {
            let got = conditional_power(z, t, c);
            assert!((got - want).abs() < 1e-6, "z {z} t {t}: {got} vs {want}");
        }
        for t in [0.1, 0.4, 0.9] {
            let z = c * f64::sqrt(t);
            assert!((conditional_power(z, t, c) - 0.5).abs() < 1e-6);
        }
        // More evidence now, more power later; none left at the end.
        assert!(conditional_power(1.2, 0.3, c) > conditional_power(1.0, 0.3, c));
        assert_eq!(conditional_power(2.5, 1.0, c), 1.0);
        assert_eq!(conditional_power(1.5, 1.0, c), 0.0);
        // A p-value's z, in both tails' precision.
        assert!((z_of_p(0.05) - c).abs() < 1e-6);
        assert!((z_of_p(1e-30) - 11.5239).abs() < 1e-3, "{}", z_of_p(1e-30));
        assert!(z_of_p(1.0).abs() < 1e-6, "{}", z_of_p(1.0));
    }

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn the_normal_functions_are_accurate() {
        assert!((norm_cdf(1.959_963_985) - 0.975).abs() < 1e-7);
        assert!((norm_quantile(0.975) - 1.959_964).abs() < 1e-5);
        assert!((norm_quantile(1.0 - 5.4e-7) - 4.877).abs() < 2e-3);
    }

    /// Jennison & Turnbull (2000), Tables 2.1 and 2.3: C_P(K, 0.05) and C_B(K, 0.05).
    #[test]
    fn classical_constants_match_the_published_tables() {
        let pocock = [(2, 2.178), (3, 2.289), (4, 2.361), (5, 2.413)];
        for (k, want) in pocock {
            let got = pocock_constant(0.05, k);
            assert!((got - want).abs() < 6e-4, "Pocock K={k}: {got} vs {want}");
        }
        let obf = [(2, 1.977), (3, 2.004), (4, 2.024), (5, 2.040)];
        for (k, want) in obf {
            let got = obrien_fleming_constant(0.05, k);
            assert!(
                (got - want).abs() < 6e-4,
                "O'Brien-Fleming K={k}: {got} vs {want}"
            );
        }
    }

    /// DeMets & Lan (1994), Table I (two-sided α = 0.05, five equally spaced looks), to the
    /// four decimals gsDesign prints for `sfLDOF` (one-sided 0.025 per tail).
    #[test]
    fn spending_boundaries_match_the_published_table() {
        let info = [1.0, 2.0, 3.0, 4.0, 5.0];
        let obf = spending_boundaries(0.05, Spending::OBrienFleming, &info, 5.0);
        assert!(
            close(&obf, &[4.8769, 3.3569, 2.6803, 2.2898, 2.0310], 2e-4),
            "{obf:?}"
        );
        let pocock = spending_boundaries(0.05, Spending::Pocock, &info, 5.0);
        assert!(
            close(&pocock, &[2.438, 2.427, 2.410, 2.397, 2.386], 1e-3),
            "{pocock:?}"
        );
        // Either way the chance of ever crossing under H0 is α.
        for c in [&obf, &pocock] {
            let p = crossing_probability(c, &info);
            assert!((p - 0.05).abs() < 2e-4, "{p}");
        }
    }

    #[test]
    fn unequal_looks_spend_what_the_function_says_and_one_look_is_the_plain_test() {
        let one = spending_boundaries(0.05, Spending::OBrienFleming, &[7.0], 7.0);
        assert!((one[0] - 1.96).abs() < 1e-3, "{one:?}");
        // Looks at 3, 4 and 10 seeds per group (information n/2), planned up to 10.
        let info = [1.5, 2.0, 5.0];
        let c = spending_boundaries(0.05, Spending::OBrienFleming, &info, 5.0);
        let p = crossing_probability(&c, &info);
        assert!((p - 0.05).abs() < 2e-4, "{p}");
        assert!(c[0] > c[1] && c[1] > c[2] && c[2] > 1.96, "{c:?}");
        // Stopping before the planned maximum spends less than α.
        let early = &info[..2];
        let p = crossing_probability(&c[..2], early);
        let spent = Spending::OBrienFleming.spent(0.05, 2.0 / 5.0);
        assert!((p - spent).abs() < 1e-4, "{p} vs {spent}");
        assert!(nominal_p(c[2]) < 0.05);
    }
}
