//! Statistics of the paired evaluation: means, confidence intervals of the mean, the paired t-test
//! and the Wilcoxon signed-rank test (what `actor evaluate` and `report` print).
//!
//! The distributions come from `statrs` (Student's t quantile and CDF, the normal CDF); the
//! Wilcoxon signed-rank test is written here because no kept crate has it. Conventions follow
//! SciPy's defaults (`scipy.stats.ttest_rel`, `scipy.stats.wilcoxon(zero_method="wilcox",
//! correction=False)`), so a user can check any number with SciPy:
//!
//! - the 95 % confidence interval of a mean is `x̄ ± t₀.₉₇₅,ₙ₋₁ · s/√n` (`s` the sample standard
//!   deviation); it is undefined (NaN) for fewer than two values;
//! - the paired t-test is two-sided on the differences `a − b`;
//! - the Wilcoxon test drops zero differences, ranks the absolute differences (ties get their mean
//!   rank), takes `T = min(W⁺, W⁻)` and is two-sided; its p-value is exact (the distribution of the
//!   rank sum by counting) when at most 50 differences remain and none tie, else the normal
//!   approximation with the tie correction of the variance.

use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

/// Two-sided significance level of every verdict.
pub const ALPHA: f64 = 0.05;

/// Largest number of non-zero differences for which the Wilcoxon p-value is computed exactly.
pub const WILCOXON_EXACT_MAX: usize = 50;

/// Arithmetic mean (NaN for no values).
pub fn mean(x: &[f64]) -> f64 {
    if x.is_empty() { f64::NAN } else { x.iter().sum::<f64>() / x.len() as f64 }
}

/// Sample standard deviation (divisor `n − 1`; NaN for fewer than two values).
pub fn sample_std(x: &[f64]) -> f64 {
    if x.len() < 2 {
        return f64::NAN;
    }
    let m = mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
}

/// The `p` quantile of Student's t distribution with `df` degrees of freedom (NaN for `df < 1`).
pub fn t_quantile(p: f64, df: f64) -> f64 {
    match StudentsT::new(0.0, 1.0, df) {
        Ok(t) if df >= 1.0 => t.inverse_cdf(p),
        _ => f64::NAN,
    }
}

/// A mean with its 95 % confidence interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanCi {
    /// Number of values.
    pub n: usize,
    /// Their mean.
    pub mean: f64,
    /// Their sample standard deviation.
    pub std: f64,
    /// `mean − t₀.₉₇₅,ₙ₋₁ · std/√n`.
    pub low: f64,
    /// `mean + t₀.₉₇₅,ₙ₋₁ · std/√n`.
    pub high: f64,
}

/// The mean of `x` with its 95 % confidence interval (bounds NaN for fewer than two values).
pub fn mean_ci95(x: &[f64]) -> MeanCi {
    let n = x.len();
    let (m, s) = (mean(x), sample_std(x));
    let half = t_quantile(0.975, n as f64 - 1.0) * s / (n as f64).sqrt();
    MeanCi { n, mean: m, std: s, low: m - half, high: m + half }
}

/// A paired comparison of `a` against `b` (trial `i` of both from the same start).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Paired {
    /// The differences `a − b`: their mean and its 95 % confidence interval.
    pub difference: MeanCi,
    /// Paired t statistic.
    pub t: f64,
    /// Two-sided p-value of the paired t-test.
    pub t_test_p: f64,
    /// Wilcoxon signed-rank statistic `T = min(W⁺, W⁻)`.
    pub wilcoxon_t: f64,
    /// Two-sided p-value of the Wilcoxon signed-rank test.
    pub wilcoxon_p: f64,
    /// Whether the Wilcoxon p-value is exact (else the normal approximation).
    pub wilcoxon_exact: bool,
    /// Both tests reject equality at [`ALPHA`].
    pub significant: bool,
}

/// Why a paired comparison could not be made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PairedError {
    /// The two samples differ in length.
    #[error("paired samples differ in length: {0} and {1}")]
    Length(usize, usize),
    /// Fewer than two pairs.
    #[error("a paired comparison needs at least two pairs, got {0}")]
    TooFew(usize),
}

/// Compares `a` with `b` pairwise: the mean difference with its confidence interval, the paired
/// t-test and the Wilcoxon signed-rank test. `significant` holds when both p-values are below
/// [`ALPHA`], so a verdict never rests on the normality assumption alone.
pub fn paired(a: &[f64], b: &[f64]) -> Result<Paired, PairedError> {
    if a.len() != b.len() {
        return Err(PairedError::Length(a.len(), b.len()));
    }
    if a.len() < 2 {
        return Err(PairedError::TooFew(a.len()));
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let difference = mean_ci95(&d);
    let (t, t_test_p) = t_test_one_sample(&d);
    let w = wilcoxon(&d);
    Ok(Paired {
        difference,
        t,
        t_test_p,
        wilcoxon_t: w.statistic,
        wilcoxon_p: w.p,
        wilcoxon_exact: w.exact,
        significant: t_test_p < ALPHA && w.p < ALPHA,
    })
}

/// The Pitman–Morgan test of equal variances for paired samples: `(var(a)/var(b), p)`. With
/// `r` the correlation of `a + b` and `a − b` (zero exactly when the variances are equal),
/// `t = r·√(n−2)/√(1−r²)` has n − 2 degrees of freedom; two-sided. NaN for fewer than 3 pairs.
pub fn pitman_morgan(a: &[f64], b: &[f64]) -> (f64, f64) {
    let n = a.len().min(b.len());
    let (va, vb) = (sample_std(&a[..n]).powi(2), sample_std(&b[..n]).powi(2));
    let ratio = va / vb;
    if n < 3 {
        return (ratio, f64::NAN);
    }
    let s: Vec<f64> = a.iter().zip(b).map(|(x, y)| x + y).collect();
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let (ms, md) = (mean(&s), mean(&d));
    let cov: f64 = s.iter().zip(&d).map(|(x, y)| (x - ms) * (y - md)).sum();
    let (ss, sd) = (s.iter().map(|x| (x - ms).powi(2)).sum::<f64>(), d.iter().map(|y| (y - md).powi(2)).sum::<f64>());
    if ss == 0.0 || sd == 0.0 {
        return (ratio, if va == vb { 1.0 } else { 0.0 });
    }
    let r = cov / (ss * sd).sqrt();
    if r.abs() >= 1.0 {
        return (ratio, 0.0);
    }
    let t = r * ((n - 2) as f64).sqrt() / (1.0 - r * r).sqrt();
    let dist = StudentsT::new(0.0, 1.0, (n - 2) as f64).expect("df >= 1");
    (ratio, (2.0 * dist.cdf(-t.abs())).min(1.0))
}

/// Two-sided one-sample t-test of mean zero: `(t, p)`. Identical values give `t = ±∞, p = 0`
/// (or `t = 0, p = 1` when they are all zero).
pub fn t_test_one_sample(d: &[f64]) -> (f64, f64) {
    let n = d.len() as f64;
    let (m, s) = (mean(d), sample_std(d));
    if s == 0.0 || !s.is_finite() {
        return if m == 0.0 { (0.0, 1.0) } else { (m.signum() * f64::INFINITY, 0.0) };
    }
    let t = m / (s / n.sqrt());
    let dist = StudentsT::new(0.0, 1.0, n - 1.0).expect("df >= 1");
    (t, (2.0 * dist.cdf(-t.abs())).min(1.0))
}

/// The result of [`wilcoxon`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wilcoxon {
    /// `T = min(W⁺, W⁻)`.
    pub statistic: f64,
    /// Two-sided p-value.
    pub p: f64,
    /// Exact (counting) rather than the normal approximation.
    pub exact: bool,
    /// Non-zero differences ranked.
    pub n: usize,
}

/// The Wilcoxon signed-rank test of the differences `d` (two-sided; see the module docs).
pub fn wilcoxon(d: &[f64]) -> Wilcoxon {
    let nz: Vec<f64> = d.iter().copied().filter(|v| *v != 0.0).collect();
    let n = nz.len();
    if n == 0 {
        return Wilcoxon { statistic: 0.0, p: 1.0, exact: true, n };
    }
    // Average ranks of |d|.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| nz[i].abs().total_cmp(&nz[j].abs()));
    let mut ranks = vec![0.0; n];
    let mut tie_term = 0.0; // Σ (t³ − t) over tie groups
    let mut i = 0;
    while i < n {
        let mut j = i + 1;
        while j < n && nz[order[j]].abs() == nz[order[i]].abs() {
            j += 1;
        }
        let r = (i + j + 1) as f64 / 2.0; // mean of ranks i+1 ..= j
        for &k in &order[i..j] {
            ranks[k] = r;
        }
        let t = (j - i) as f64;
        tie_term += t * t * t - t;
        i = j;
    }
    let w_plus: f64 = nz.iter().zip(&ranks).filter(|(v, _)| **v > 0.0).fold(0.0, |s, (_, r)| s + r); // not sum(): an empty f64 sum is −0.0
    let total = (n * (n + 1)) as f64 / 2.0;
    let w_minus = total - w_plus;
    let statistic = w_plus.min(w_minus);
    if n <= WILCOXON_EXACT_MAX && tie_term == 0.0 {
        // counts[s] = number of sign assignments whose positive-rank sum is s (ranks 1..=n).
        let max = n * (n + 1) / 2;
        let mut counts = vec![0f64; max + 1];
        counts[0] = 1.0;
        for r in 1..=n {
            for s in (r..=max).rev() {
                counts[s] += counts[s - r];
            }
        }
        let below: f64 = counts[..=(statistic as usize)].iter().sum();
        let p = (2.0 * below / 2f64.powi(n as i32)).min(1.0);
        return Wilcoxon { statistic, p, exact: true, n };
    }
    let nf = n as f64;
    let mean = nf * (nf + 1.0) / 4.0;
    let var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - tie_term / 48.0;
    let p = if var <= 0.0 {
        1.0
    } else {
        let z = (statistic - mean) / var.sqrt();
        (2.0 * Normal::standard().cdf(-z.abs())).min(1.0)
    };
    Wilcoxon { statistic, p, exact: false, n }
}

/// The paper's smoothing of a learning curve (Fig. 3 left): `C̄₀ = C₀`,
/// `C̄ₜ₊₁ = α·C̄ₜ + (1 − α)·Cₜ₊₁` with `α = 0.99`; returns `C̄` for every episode.
///
/// The paper writes `C̄_{τ+1} = 0.99·C̄_τ + 0.01·C_τ` without saying where `C̄` starts; starting at
/// the first return (rather than 0) keeps the early curve from being dragged towards zero.
pub fn smooth(returns: &[f64], alpha: f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(returns.len());
    let mut c = returns.first().copied().unwrap_or(0.0);
    for (i, &r) in returns.iter().enumerate() {
        if i > 0 {
            c = alpha * c + (1.0 - alpha) * r;
        }
        out.push(c);
    }
    out
}

/// The trailing mean over `window` values (over all of them while fewer have come).
pub fn trailing_mean(values: &[f64], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(values.len());
    let mut sum = 0.0;
    for (i, &r) in values.iter().enumerate() {
        sum += r;
        if i >= window {
            sum -= values[i - window];
        }
        out.push(sum / (i + 1).min(window) as f64);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_and_trailing_mean_by_hand() {
        let r = [10.0, 20.0, 30.0];
        assert_eq!(smooth(&r, 0.5), vec![10.0, 15.0, 22.5]);
        assert_eq!(trailing_mean(&r, 2), vec![10.0, 15.0, 25.0]);
        assert!(trailing_mean(&[], 100).is_empty());
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1e-300)
    }

    #[test]
    fn t_quantiles_match_tables() {
        // scipy.stats.t.ppf(0.975, df) for n = 2, 5, 30, 100.
        for (df, want) in [
            (1.0, 12.706204736174694),
            (4.0, 2.7764451051977934),
            (29.0, 2.045229642132703),
            (99.0, 1.9842169515864174),
        ] {
            let got = t_quantile(0.975, df);
            assert!(close(got, want, 1e-9), "df {df}: {got} != {want}");
        }
        assert!(t_quantile(0.975, 0.0).is_nan());
    }

    #[test]
    fn confidence_interval_by_hand() {
        // 1..5: mean 3, s = √2.5, half-width 2.7764451·√2.5/√5 = 1.9632432.
        let ci = mean_ci95(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(ci.mean, 3.0);
        assert!(close(ci.std, 2.5f64.sqrt(), 1e-12));
        assert!(close(ci.low, 1.0367568385224428, 1e-9) && close(ci.high, 4.963243161477557, 1e-9), "{ci:?}");
        // n = 2: 0 and 2 → mean 1, s = √2, half = 12.7062047·√2/√2.
        let ci = mean_ci95(&[0.0, 2.0]);
        assert!(close(ci.high - 1.0, 12.706204736174694, 1e-9), "{ci:?}");
        assert!(mean_ci95(&[1.0]).low.is_nan());
    }

    #[test]
    fn paired_t_test_on_students_sleep_data() {
        // Cushny & Peebles' sleep data as Student (1908) analysed it: t = 4.062, p = 0.00283.
        let g1 = [0.7, -1.6, -0.2, -1.2, -0.1, 3.4, 3.7, 0.8, 0.0, 2.0];
        let g2 = [1.9, 0.8, 1.1, 0.1, -0.1, 4.4, 5.5, 1.6, 4.6, 3.4];
        let p = paired(&g2, &g1).unwrap();
        assert!(close(p.t, 4.062127683382037, 1e-9), "{p:?}");
        assert!(close(p.t_test_p, 0.002832890197384273, 1e-7), "{p:?}");
        assert!(close(p.difference.mean, 1.58, 1e-12));
        // Ties (two differences of 1.3 up to rounding, one zero dropped) → normal approximation.
        let d = [1.2, 2.4, 1.3, 1.3, 0.0, 1.0, 1.8, 0.8, 4.6, 1.4];
        let w = wilcoxon(&d);
        assert_eq!((w.statistic, w.exact, w.n), (0.0, false, 9));
        assert!(close(w.p, 0.007632441648205508, 1e-9), "{w:?}");
    }

    #[test]
    #[allow(clippy::approx_constant)] // 3.14 is a measurement of the example, not π
    fn wilcoxon_exact_against_hollander_wolfe() {
        // Hollander & Wolfe's depression example (scipy's docs): T = 5, exact p = 0.0390625.
        let x = [1.83, 0.50, 1.62, 2.48, 1.68, 1.88, 1.55, 3.06, 1.30];
        let y = [0.878, 0.647, 0.598, 2.05, 1.06, 1.29, 1.06, 3.14, 1.29];
        let p = paired(&x, &y).unwrap();
        assert_eq!((p.wilcoxon_t, p.wilcoxon_exact), (5.0, true));
        assert!(close(p.wilcoxon_p, 0.0390625, 1e-12), "{p:?}");
        assert!(close(p.t_test_p, 0.016176627434908088, 1e-7), "{p:?}");
        assert!(p.significant);
        // By hand: the ranks of |d| are |d| itself, W⁻ = 1+2+7 = 10, W⁺ = 26, T = 10; 40 of the
        // 2⁸ sign patterns have a rank sum ≤ 10, so p = 2·40/256.
        let w = wilcoxon(&[3.0, -1.0, 4.0, -2.0, 5.0, 6.0, -7.0, 8.0]);
        assert_eq!(w.statistic, 10.0, "W⁻ = 1+2+7 = 10");
        assert!(close(w.p, 0.3125, 1e-12), "{w:?}");
    }

    #[test]
    fn wilcoxon_large_sample_uses_the_tie_corrected_normal() {
        // scipy.stats.wilcoxon of these 60 values (ties among them): T = 483.5, p = 0.0014874.
        let a = [
            1.4, 0.6, 2.9, 1.3, -0.6, 2.1, 4.9, 3.8, -1.1, -2.8, -0.9, 1.1, -6.0, 0.3, -2.7, -1.2, -0.6, 0.1, 2.2, 4.1,
            0.6, 5.1, -1.0, 2.1, 3.7, 1.3, -1.2, -1.8, -0.4, 1.7, -2.0, 0.4, 0.5, 2.6, 1.6, 2.1, -1.0, 0.6, 3.4, 5.5,
            -2.8, 5.5, 5.0, 3.3, 1.8, 0.1, 5.4, 6.9, 6.4, 4.9, 2.1, -2.6, 1.0, 3.0, -2.9, 2.2, 2.3, 3.1, -2.6, -1.0,
        ];
        let w = wilcoxon(&a);
        assert_eq!((w.statistic, w.exact), (483.5, false));
        assert!(close(w.p, 0.001487436222093624, 1e-9), "{w:?}");
    }

    #[test]
    fn degenerate_comparisons() {
        let same = paired(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]).unwrap();
        assert_eq!((same.t_test_p, same.wilcoxon_p, same.significant), (1.0, 1.0, false));
        let shifted = paired(&[2.0, 3.0, 4.0], &[1.0, 2.0, 3.0]).unwrap();
        assert_eq!(shifted.t_test_p, 0.0);
        assert!(!shifted.significant, "3 pairs can never reach Wilcoxon p < 0.05 (min 0.25)");
        assert_eq!(paired(&[1.0], &[2.0]), Err(PairedError::TooFew(1)));
        assert_eq!(paired(&[1.0, 2.0], &[2.0]), Err(PairedError::Length(2, 1)));
    }

    #[test]
    fn pitman_morgan_by_hand() {
        // a = (1, 2, 3, 4), b = (2, 2, 3, 3): s = (3, 4, 6, 7), d = (−1, 0, 0, 1);
        // cov(s, d) = Σ(s − 5)(d − 0) = 2 + 0 + 0 + 2 = 4, Σ(s − 5)² = 10, Σd² = 2 → r = 4/√20;
        // t = r·√2/√(1 − r²) = √8; with 2 df the two-sided p is 1 − t/√(2 + t²) = 1 − √0.8.
        let (ratio, p) = pitman_morgan(&[1.0, 2.0, 3.0, 4.0], &[2.0, 2.0, 3.0, 3.0]);
        assert!(close(ratio, (5.0 / 3.0) / (1.0 / 3.0), 1e-12), "{ratio}");
        assert!(close(p, 1.0 - 0.8f64.sqrt(), 1e-9), "{p}");
    }

    #[test]
    fn smoothing_by_hand() {
        let s = smooth(&[100.0, 0.0, 50.0], 0.99);
        assert_eq!(s[0], 100.0);
        assert!(close(s[1], 99.0, 1e-12));
        assert!(close(s[2], 0.99 * 99.0 + 0.5, 1e-12));
        assert!(smooth(&[], 0.99).is_empty());
    }
}
