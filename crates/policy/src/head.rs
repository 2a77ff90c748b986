//! The policy head outside the graph: `logits = W·features + b` in nalgebra, softmax and action
//! selection. Stage 2 perturbs this small matrix thousands of times; applying it here costs one
//! 33×F product and never re-optimises the ONNX graph.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::PolicyError;

/// How an action is chosen from the policy's distribution.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionMode {
    /// Sample from softmax(logits) (what Stage 2 optimises: the stochastic policy).
    #[default]
    Sample,
    /// The most probable action.
    Greedy,
}

impl std::str::FromStr for ActionMode {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self, PolicyError> {
        match s {
            "sample" => Ok(ActionMode::Sample),
            "greedy" => Ok(ActionMode::Greedy),
            _ => Err(PolicyError::Input(format!(
                "mode {s:?}: expected sample or greedy"
            ))),
        }
    }
}

/// A linear policy head: `A × F` weights and `A` biases.
#[derive(Clone, Debug, PartialEq)]
pub struct Head {
    pub weight: DMatrix<f32>,
    pub bias: DVector<f32>,
}

impl Head {
    /// From row-major `[A, F]` weights and `[A]` biases.
    pub fn from_rows(actions: usize, features: usize, weight: &[f32], bias: &[f32]) -> Self {
        Self {
            weight: DMatrix::from_row_slice(actions, features, weight),
            bias: DVector::from_column_slice(bias),
        }
    }

    /// From Stage 2's flat parameter vector: the `A·F` weights row-major, then the `A` biases.
    pub fn from_theta(actions: usize, features: usize, theta: &[f64]) -> Self {
        let w: Vec<f32> = theta[..actions * features]
            .iter()
            .map(|&v| v as f32)
            .collect();
        let b: Vec<f32> = theta[actions * features..]
            .iter()
            .map(|&v| v as f32)
            .collect();
        Self::from_rows(actions, features, &w, &b)
    }

    /// The flat parameter vector (see [`Head::from_theta`]).
    pub fn theta(&self) -> Vec<f64> {
        let (w, b) = self.rows();
        w.iter().chain(&b).map(|&v| f64::from(v)).collect()
    }

    /// Row-major weights `[A, F]` and biases.
    pub fn rows(&self) -> (Vec<f32>, Vec<f32>) {
        (
            self.weight.transpose().as_slice().to_vec(),
            self.bias.as_slice().to_vec(),
        )
    }

    pub fn actions(&self) -> usize {
        self.weight.nrows()
    }

    /// The length of the flat parameter vector, `A·F + A`.
    pub fn theta_len(&self) -> usize {
        self.actions() * (self.features() + 1)
    }

    pub fn features(&self) -> usize {
        self.weight.ncols()
    }

    /// Logits for a batch of feature rows (`[n, F]` row-major) into `[n, A]`.
    pub fn logits(&self, features: &[f32]) -> Vec<f32> {
        let f = self.features();
        let n = features.len() / f;
        // Column-major F × n is exactly the row-major n × F slice.
        let x = DMatrix::from_column_slice(f, n, features);
        let mut y = &self.weight * x;
        for mut col in y.column_iter_mut() {
            col += &self.bias;
        }
        y.as_slice().to_vec()
    }
}

impl Head {
    /// Adds `weight·∇_θ log π(action | features)` to `score`, in [`Head::from_theta`]'s layout:
    /// for a softmax of `W·f + b` the gradient is `(e_action − π) ⊗ f` for the weights and
    /// `e_action − π` for the biases. `logits` are this head's for `features`. Summed over an
    /// episode's steps it is the episode's score function, exact because only the head depends
    /// on θ.
    pub fn accumulate_score(
        &self,
        features: &[f32],
        logits: &[f32],
        action: usize,
        weight: f64,
        score: &mut [f64],
    ) {
        let (a, f) = (self.actions(), self.features());
        debug_assert_eq!(score.len(), a * f + a);
        let p = softmax(logits);
        let (weights, biases) = score.split_at_mut(a * f);
        for (k, (row, bias)) in weights.chunks_exact_mut(f).zip(biases).enumerate() {
            let c = weight * f64::from(f32::from(k == action) - p[k]);
            if c == 0.0 {
                continue;
            }
            *bias += c;
            for (s, &x) in row.iter_mut().zip(features) {
                *s += c * f64::from(x);
            }
        }
    }
}

/// Softmax of one row of logits, stable against large values.
pub fn softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exp: Vec<f32> = logits.iter().map(|&l| (l - max).exp()).collect();
    let sum: f32 = exp.iter().sum();
    exp.into_iter().map(|e| e / sum).collect()
}

/// Picks an action from one row of logits. Sampling uses one uniform draw and the inverse CDF,
/// so two slightly different heads fed the same generator mostly pick the same action — the
/// correlation common random numbers rely on.
pub fn select(logits: &[f32], mode: ActionMode, rng: &mut impl Rng) -> usize {
    match mode {
        ActionMode::Greedy => argmax(logits),
        ActionMode::Sample => {
            let p = softmax(logits);
            let u: f32 = rng.random();
            let mut acc = 0.0;
            for (i, pi) in p.iter().enumerate() {
                acc += pi;
                if u < acc {
                    return i;
                }
            }
            // Rounding left the cumulative sum just under 1: the last action with mass.
            p.iter().rposition(|&pi| pi > 0.0).unwrap_or(0)
        }
    }
}

/// Index of the largest logit (the first on ties).
pub fn argmax(logits: &[f32]) -> usize {
    logits
        .iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, &v)| {
            if v > best.1 { (i, v) } else { best }
        })
        .0
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// The score against a central difference of `log softmax` computed in f64 on a 3×4 head.
    #[test]
    fn the_score_is_the_gradient_of_the_log_probability() {
        let theta: Vec<f64> = (0..15).map(|i| ((i * 7 % 11) as f64 - 5.0) / 8.0).collect();
        let x = [0.5f32, -1.0, 0.25, 2.0];
        let log_p = |t: &[f64], a: usize| {
            let l: Vec<f64> = (0..3)
                .map(|k| t[12 + k] + (0..4).map(|j| t[k * 4 + j] * f64::from(x[j])).sum::<f64>())
                .collect();
            let max = l.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            l[a] - max - l.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
        };
        for action in 0..3 {
            let h = Head::from_theta(3, 4, &theta);
            let mut score = vec![0.0; 15];
            h.accumulate_score(&x, &h.logits(&x), action, 1.0, &mut score);
            for i in 0..15 {
                let (mut up, mut down) = (theta.clone(), theta.clone());
                up[i] += 1e-5;
                down[i] -= 1e-5;
                let fd = (log_p(&up, action) - log_p(&down, action)) / 2e-5;
                assert!(
                    (score[i] - fd).abs() < 1e-5,
                    "action {action}, θ[{i}]: {} vs {fd}",
                    score[i]
                );
            }
        }
    }

    #[test]
    fn head_applies_w_times_features_plus_b() {
        let h = Head::from_rows(2, 3, &[1.0, 2.0, 3.0, -1.0, 0.0, 1.0], &[0.5, -0.5]);
        let y = h.logits(&[1.0, 1.0, 1.0, 2.0, 0.0, 1.0]);
        assert_eq!(y, [6.5, -0.5, 5.5, -1.5]);
        assert_eq!(Head::from_theta(2, 3, &h.theta()), h);
    }

    #[test]
    fn sampling_follows_the_softmax() {
        let logits = [0.0f32, (2.0f32).ln(), f32::NEG_INFINITY];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut counts = [0u32; 3];
        for _ in 0..30_000 {
            counts[select(&logits, ActionMode::Sample, &mut rng)] += 1;
        }
        // Probabilities 1/3, 2/3, 0.
        assert!(
            (counts[1] as f64 / 30_000.0 - 2.0 / 3.0).abs() < 0.01,
            "{counts:?}"
        );
        assert_eq!(counts[2], 0);
        assert_eq!(select(&logits, ActionMode::Greedy, &mut rng), 1);
        let p = softmax(&[1000.0, 1000.0]);
        assert_eq!(p, [0.5, 0.5]);
    }
}
