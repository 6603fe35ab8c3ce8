//! Gaussian samples from any seeded `rand` generator (the workspace has no `rand_distr`).

use rand::Rng;

/// One sample of N(0, 1), by the Box–Muller transform (two uniforms per sample; the second
/// normal is thrown away so that every call consumes the same amount of randomness).
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    // u1 in (0, 1]: ln(u1) is finite.
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// One sample of N(0, sigma²); exactly 0 when `sigma` is 0, without touching the generator.
pub fn gaussian<R: Rng + ?Sized>(rng: &mut R, sigma: f64) -> f64 {
    if sigma == 0.0 {
        0.0
    } else {
        sigma * standard_normal(rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn moments_of_standard_normal() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| standard_normal(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / f64::from(n);
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / f64::from(n);
        let within_1 = xs.iter().filter(|x| x.abs() < 1.0).count() as f64 / f64::from(n);
        // Standard errors: mean 1/sqrt(n) = 0.0022, variance sqrt(2/n) = 0.0032.
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.015, "{var}");
        assert!((within_1 - 0.6827).abs() < 0.005, "{within_1}");
        assert_eq!(gaussian(&mut rng, 0.0), 0.0);
    }
}
