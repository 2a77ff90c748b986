//! PPO's maths: generalised advantage estimation, advantage normalisation and the clipped
//! surrogate loss with its value and entropy terms.

use burn::prelude::*;
use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{DataError, TensorData};

/// Generalised advantage estimation over one window of `T` steps for `E` environments, stored
/// step-major (`[t·E + e]`). `dones[t·E + e]` marks that step `t` ended the episode (no
/// bootstrapping across it); `last_values` are the values of the states after the window.
/// Returns `(advantages, returns)`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    last_values: &[f32],
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let e = last_values.len();
    let t_len = rewards.len() / e;
    let mut adv = vec![0.0f32; rewards.len()];
    for (env, &last) in last_values.iter().enumerate() {
        let mut next_adv = 0.0;
        let mut next_value = last;
        for t in (0..t_len).rev() {
            let k = t * e + env;
            let live = if dones[k] { 0.0 } else { 1.0 };
            let delta = rewards[k] + gamma * next_value * live - values[k];
            next_adv = delta + gamma * lambda * live * next_adv;
            adv[k] = next_adv;
            next_value = values[k];
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// Normalises to zero mean and unit variance (advantage normalisation).
pub fn normalise(x: &mut [f32]) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let sd = var.sqrt() + 1e-8;
    x.iter_mut().for_each(|v| *v = (*v - mean) / sd);
}

/// The PPO loss terms of one minibatch, from the network's fresh outputs.
pub struct Loss {
    pub total: Tensor<1>,
    pub policy: f32,
    pub value: f32,
    pub entropy: f32,
    pub approx_kl: f32,
    pub clip_fraction: f32,
}

/// Clipped surrogate + value loss − entropy bonus (Schulman et al. 2017, eq. 9).
#[allow(clippy::too_many_arguments)]
pub fn ppo_loss(
    logits: Tensor<2>,
    values: Tensor<2>,
    actions: &[i64],
    old_logp: &[f32],
    advantages: &[f32],
    returns: &[f32],
    clip: f32,
    vf_coef: f32,
    ent_coef: f32,
) -> Result<Loss, DataError> {
    let device = logits.device();
    let n = actions.len();
    let logp_all = log_softmax(logits.clone(), 1);
    let idx = Tensor::<2, Int>::from_data(TensorData::new(actions.to_vec(), [n, 1]), &device);
    let logp = logp_all.clone().gather(1, idx).reshape([n]);
    let old = Tensor::<1>::from_data(TensorData::new(old_logp.to_vec(), [n]), &device);
    let adv = Tensor::<1>::from_data(TensorData::new(advantages.to_vec(), [n]), &device);
    let ret = Tensor::<1>::from_data(TensorData::new(returns.to_vec(), [n]), &device);
    let log_ratio = logp - old;
    let ratio = log_ratio.clone().exp();
    let surr1 = ratio.clone() * adv.clone();
    let surr2 = ratio.clone().clamp(1.0 - clip, 1.0 + clip) * adv;
    let policy_loss = -surr1.min_pair(surr2).mean();
    let value_loss = (values.reshape([n]) - ret).powf_scalar(2.0).mean();
    let entropy = -(softmax(logits, 1) * logp_all).sum_dim(1).mean();
    let total = policy_loss.clone() + value_loss.clone() * vf_coef - entropy.clone() * ent_coef;
    // Each is a mean: one element.
    let scalar = |t: Tensor<1>| -> Result<f32, DataError> {
        Ok(t.into_data()
            .try_to_vec::<f32>()?
            .first()
            .copied()
            .unwrap_or(f32::NAN))
    };
    let lr = log_ratio.detach();
    // The "k3" estimator of KL(old‖new): mean((r − 1) − log r), always ≥ 0.
    let approx_kl = scalar((lr.clone().exp() - 1.0 - lr.clone()).mean())?;
    let clip_fraction = scalar(((lr.exp() - 1.0).abs().greater_elem(clip)).float().mean())?;
    Ok(Loss {
        policy: scalar(policy_loss.detach())?,
        value: scalar(value_loss.detach())?,
        entropy: scalar(entropy.detach())?,
        approx_kl,
        clip_fraction,
        total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// GAE by hand for one environment, three steps, γ = 0.5, λ = 0.5, episode ending at step 1:
    /// δ₂ = r₂ + γ·V_last − V₂ = 1 + 0.5·2 − 1 = 1 → A₂ = 1;
    /// δ₁ = r₁ − V₁ = 0 − 0.5 = −0.5 (terminal: no bootstrap) → A₁ = −0.5;
    /// δ₀ = r₀ + γ·V₁ − V₀ = 1 + 0.25 − 1 = 0.25 → A₀ = 0.25 + 0.25·(−0.5) = 0.125.
    #[test]
    fn gae_matches_a_hand_computation() {
        let (adv, ret) = gae(
            &[1.0, 0.0, 1.0],
            &[1.0, 0.5, 1.0],
            &[false, true, false],
            &[2.0],
            0.5,
            0.5,
        );
        assert_eq!(adv, [0.125, -0.5, 1.0]);
        assert_eq!(ret, [1.125, 0.0, 2.0]);
    }

    #[test]
    fn gae_interleaves_environments_step_major() {
        // Two environments, two steps: [t0e0, t0e1, t1e0, t1e1]; γ = 1, λ = 1 gives plain
        // returns-to-go minus values.
        let (adv, _) = gae(
            &[1.0, 2.0, 3.0, 4.0],
            &[0.0; 4],
            &[false, false, true, false],
            &[0.0, 10.0],
            1.0,
            1.0,
        );
        assert_eq!(adv, [4.0, 16.0, 3.0, 14.0]);
    }

    #[test]
    fn advantage_normalisation_gives_zero_mean_unit_variance() {
        let mut x = vec![1.0, 2.0, 3.0, 10.0];
        normalise(&mut x);
        let mean: f32 = x.iter().sum::<f32>() / 4.0;
        let var: f32 = x.iter().map(|v| v * v).sum::<f32>() / 4.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5);
    }

    /// The clipped surrogate by hand: two samples with old log-probabilities chosen so the
    /// ratios are 1.5 and 0.5, advantages +1 and −1, ε = 0.2. Sample 1: min(1.5, 1.2) = 1.2;
    /// sample 2: min(−0.5, −0.8) = −0.8; policy loss = −(1.2 − 0.8)/2 = −0.2.
    #[test]
    fn the_clipped_surrogate_matches_a_hand_computation() {
        let device = Device::flex();
        // Uniform logits over 2 actions: log p = ln ½ for each.
        let logits = Tensor::<2>::zeros([2, 2], &device);
        let values = Tensor::<2>::from_data(TensorData::new(vec![0.5f32, 0.0], [2, 1]), &device);
        let half = 0.5f32.ln();
        let old = [half - 1.5f32.ln(), half - 0.5f32.ln()];
        let l = ppo_loss(
            logits,
            values,
            &[0, 1],
            &old,
            &[1.0, -1.0],
            &[1.5, 0.0],
            0.2,
            0.5,
            0.01,
        )
        .unwrap();
        assert!((l.policy + 0.2).abs() < 1e-6, "{}", l.policy);
        // Value loss: mean((0.5 − 1.5)², 0²) = 0.5; entropy ln 2.
        assert!((l.value - 0.5).abs() < 1e-6);
        assert!((l.entropy - 2f32.ln()).abs() < 1e-6);
        let total = l.total.into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((total - (-0.2 + 0.5 * 0.5 - 0.01 * 2f32.ln())).abs() < 1e-6);
        assert_eq!(l.clip_fraction, 1.0, "both ratios are outside [0.8, 1.2]");
    }
}
