//! Stage 3: Hamming nearest neighbours with a ratio test, kept one-to-one.

use crate::features::FeatureSet;

/// A match between feature `a` of one set and feature `b` of the other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Match {
    /// Index into the first set.
    pub a: usize,
    /// Index into the second set.
    pub b: usize,
    /// Hamming distance of the two descriptors (bits).
    pub distance: u32,
}

/// Matching thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchOptions {
    /// Best distance must be below this share of the second best (Lowe's ratio test).
    pub ratio: f32,
    /// Matches with more differing bits than this are dropped.
    pub max_distance: u32,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            ratio: 0.85,
            max_distance: 64,
        }
    }
}

/// A descriptor as four words, so a distance is four XORs and popcounts.
fn words(d: &[u8; 32]) -> [u64; 4] {
    let mut w = [0u64; 4];
    for (k, chunk) in d.chunks_exact(8).enumerate() {
        let mut b = [0u8; 8];
        b.copy_from_slice(chunk);
        w[k] = u64::from_le_bytes(b);
    }
    w
}

fn hamming(x: &[u64; 4], y: &[u64; 4]) -> u32 {
    (x[0] ^ y[0]).count_ones()
        + (x[1] ^ y[1]).count_ones()
        + (x[2] ^ y[2]).count_ones()
        + (x[3] ^ y[3]).count_ones()
}

/// For each feature of `b`, its best and second-best distances into `a`, and the best index.
fn nearest(from: &FeatureSet, into: &FeatureSet) -> Vec<Option<(usize, u32, u32)>> {
    let into_words: Vec<[u64; 4]> = into.descriptors.iter().map(words).collect();
    from.descriptors
        .iter()
        .map(|d| {
            let d = &words(d);
            let mut best = (usize::MAX, u32::MAX);
            let mut second = u32::MAX;
            for (i, e) in into_words.iter().enumerate() {
                let dist = hamming(d, e);
                if dist < best.1 {
                    second = best.1;
                    best = (i, dist);
                } else if dist < second {
                    second = dist;
                }
            }
            (best.0 != usize::MAX).then_some((best.0, best.1, second))
        })
        .collect()
}

/// Ratio-tested matches that are each other's nearest neighbour (one-to-one).
pub fn match_features(a: &FeatureSet, b: &FeatureSet, options: &MatchOptions) -> Vec<Match> {
    let b_to_a = nearest(b, a);
    let a_to_b = nearest(a, b);
    let mut out = Vec::new();
    for (ib, nn) in b_to_a.iter().enumerate() {
        let Some((ia, dist, second)) = *nn else {
            continue;
        };
        let passes_ratio = (dist as f32) < options.ratio * second as f32 || second == u32::MAX;
        let mutual = a_to_b.get(ia).copied().flatten().map(|(j, _, _)| j) == Some(ib);
        if dist <= options.max_distance && passes_ratio && mutual {
            out.push(Match {
                a: ia,
                b: ib,
                distance: dist,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Keypoint;

    fn set(descs: &[[u8; 32]]) -> FeatureSet {
        let kp = Keypoint {
            x_cells: 0.0,
            y_cells: 0.0,
            angle_deg: 0.0,
            size_cells: 31.0,
            response: 1.0,
            octave: 0,
        };
        FeatureSet {
            keypoints: vec![kp; descs.len()],
            descriptors: descs.to_vec(),
        }
    }

    fn desc(seed: u8, flips: usize) -> [u8; 32] {
        let mut d = [0u8; 32];
        for (i, x) in d.iter_mut().enumerate() {
            *x = (i as u8)
                .wrapping_mul(37)
                .wrapping_add(seed.wrapping_mul(91))
                ^ seed;
        }
        for bit in 0..flips {
            d[bit % 32] ^= 1 << (bit / 32);
        }
        d
    }

    #[test]
    fn matches_are_mutual_and_ratio_tested() {
        let a = set(&[desc(1, 0), desc(2, 0), desc(3, 0)]);
        // b0 is a slightly noisy a1; b1 (a0 with every bit flipped) is near nothing.
        let b = set(&[desc(2, 3), desc(1, 0).map(|x| !x)]);
        let m = match_features(&a, &b, &MatchOptions::default());
        assert_eq!(
            m,
            vec![Match {
                a: 1,
                b: 0,
                distance: 3
            }]
        );
    }

    #[test]
    fn ambiguous_matches_fail_the_ratio_test() {
        // Two identical descriptors in a: no unique answer for b.
        let a = set(&[desc(5, 0), desc(5, 0)]);
        let b = set(&[desc(5, 1)]);
        assert!(match_features(&a, &b, &MatchOptions::default()).is_empty());
    }

    #[test]
    fn one_to_one() {
        // Two b features both nearest to a0: at most one may keep it.
        let a = set(&[desc(7, 0), desc(40, 0)]);
        let b = set(&[desc(7, 1), desc(7, 2)]);
        let m = match_features(&a, &b, &MatchOptions::default());
        assert!(m.len() <= 1);
        assert!(m.iter().all(|m| m.a == 0 && m.b == 0));
    }
}
