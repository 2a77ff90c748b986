use super::*;

/// A deterministic "noise" of the seed, standing in for the luck of an episode draw.
fn luck(seed: u64) -> f64 {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.random_range(-1.0..1.0)
}

fn noisy_quadratic(theta: &[f64], seeds: &[u64]) -> f64 {
    let target = [1.0, -2.0, 0.5, 3.0];
    let noise: f64 = seeds.iter().map(|&s| luck(s)).sum::<f64>() / seeds.len() as f64;
    -theta
        .iter()
        .zip(target)
        .map(|(t, c)| (t - c) * (t - c))
        .sum::<f64>()
        + 0.5 * noise
}

/// The largest distance of a coordinate from [`noisy_quadratic`]'s optimum.
fn distance_to_optimum(s: &SpsaState) -> f64 {
    s.theta
        .iter()
        .zip([1.0, -2.0, 0.5, 3.0])
        .map(|(t, c)| (t - c).abs())
        .fold(0.0, f64::max)
}

fn run(
    cfg: &SpsaConfig,
    state: &mut SpsaState,
    f: impl Fn(&[f64], &[u64]) -> f64 + Sync,
    n: usize,
) {
    let f = Parallel(f);
    for _ in 0..n {
        update(cfg, state, &f).unwrap();
    }
}

#[test]
fn converges_on_a_noisy_quadratic() {
    let cfg = SpsaConfig {
        delta0: 0.1,
        perturbations: 4,
        episodes: 8,
        adam: AdamConfig {
            lr: 0.05,
            ..AdamConfig::default()
        },
        ..SpsaConfig::default()
    };
    let mut s = SpsaState::new(vec![0.0; 4], cfg.bounds, 1);
    run(&cfg, &mut s, noisy_quadratic, 400);
    assert!(distance_to_optimum(&s) < 0.1, "theta {:?}", s.theta);
}

/// Spall's gains on the same quadratic: calibrated from the first estimate, decaying.
#[test]
fn spall_gains_converge_on_a_noisy_quadratic() {
    let cfg = SpsaConfig {
        delta0: 0.1,
        perturbations: 4,
        episodes: 8,
        step: SpsaStep::Spall {
            stability: 40.0,
            alpha: 0.602,
            first_step: 0.1,
        },
        ..SpsaConfig::default()
    };
    let mut s = SpsaState::new(vec![0.0; 4], cfg.bounds, 1);
    run(&cfg, &mut s, noisy_quadratic, 400);
    let a = s.spall_a.expect("calibrated at the first update");
    assert!(a > 0.0);
    assert!(distance_to_optimum(&s) < 0.1, "theta {:?}", s.theta);
    let saved: SpsaState = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
    assert_eq!(
        saved, s,
        "the calibrated gain is part of the resumable state"
    );
}

#[test]
fn climbs_a_noisy_rosenbrock_valley() {
    // Maximise −Rosenbrock(x, y); optimum (1, 1), value 0. Start at (−1, 1), value −4.
    let f = |t: &[f64], seeds: &[u64]| {
        let (x, y) = (t[0], t[1]);
        -((1.0 - x).powi(2) + 100.0 * (y - x * x).powi(2)) + 0.01 * luck(seeds[0])
    };
    let cfg = SpsaConfig {
        delta0: 0.01,
        perturbations: 8,
        episodes: 1,
        adam: AdamConfig {
            lr: 0.01,
            ..AdamConfig::default()
        },
        ..SpsaConfig::default()
    };
    let mut s = SpsaState::new(vec![-1.0, 1.0], cfg.bounds, 3);
    run(&cfg, &mut s, f, 3000);
    let dist = ((s.theta[0] - 1.0).powi(2) + (s.theta[1] - 1.0).powi(2)).sqrt();
    assert!(dist < 0.1, "theta {:?}", s.theta);
}

#[test]
fn the_box_projection_holds() {
    let cfg = SpsaConfig {
        bounds: (-0.5, 0.5),
        adam: AdamConfig {
            lr: 0.1,
            ..AdamConfig::default()
        },
        ..SpsaConfig::default()
    };
    let mut s = SpsaState::new(vec![0.0; 4], cfg.bounds, 2);
    run(&cfg, &mut s, noisy_quadratic, 100);
    // The optimum (1, −2, 0.5, 3) is outside the box: θ ends on its faces.
    assert_eq!(s.theta[0], 0.5);
    assert_eq!(s.theta[1], -0.5);
    assert_eq!(s.theta[3], 0.5);
}

/// Regression: the state's comment promised a projected start that nothing did.
#[test]
fn a_start_outside_the_box_is_projected_onto_it() {
    let s = SpsaState::new(vec![-3.0, 0.25, 7.0], (-1.0, 1.0), 0);
    assert_eq!(s.theta, vec![-1.0, 0.25, 1.0]);
}

#[test]
fn resuming_from_a_saved_state_continues_bit_identically() {
    let cfg = SpsaConfig::default();
    let mut straight = SpsaState::new(vec![0.1, -0.2, 0.3, 0.0], cfg.bounds, 9);
    run(&cfg, &mut straight, noisy_quadratic, 20);
    let mut first = SpsaState::new(vec![0.1, -0.2, 0.3, 0.0], cfg.bounds, 9);
    run(&cfg, &mut first, noisy_quadratic, 8);
    let saved = serde_json::to_string(&first).unwrap();
    drop(first);
    let mut resumed: SpsaState = serde_json::from_str(&saved).unwrap();
    run(&cfg, &mut resumed, noisy_quadratic, 12);
    assert_eq!(resumed, straight);
}

/// An objective that fails (as a cancelled rollout does) on its first evaluation.
struct Interrupted;

impl NoisyObjective for Interrupted {
    fn evaluate(&self, _: &[Probe]) -> Result<Vec<f64>, TrainError> {
        Err(TrainError::Objective("cancelled".into()))
    }
}

#[test]
fn an_interrupted_update_leaves_the_state_to_resume_into_the_same_run() {
    let cfg = SpsaConfig::default();
    let mut straight = SpsaState::new(vec![0.1, -0.2, 0.3, 0.0], cfg.bounds, 9);
    run(&cfg, &mut straight, noisy_quadratic, 6);
    let mut interrupted = SpsaState::new(vec![0.1, -0.2, 0.3, 0.0], cfg.bounds, 9);
    run(&cfg, &mut interrupted, noisy_quadratic, 3);
    let before = interrupted.clone();
    assert!(update(&cfg, &mut interrupted, &Interrupted).is_err());
    assert_eq!(interrupted, before);
    run(&cfg, &mut interrupted, noisy_quadratic, 3);
    assert_eq!(interrupted, straight);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let cfg = SpsaConfig::default();
    let go = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut s = SpsaState::new(vec![0.0; 4], cfg.bounds, 4);
            run(&cfg, &mut s, noisy_quadratic, 10);
            s
        })
    };
    assert_eq!(go(1), go(3));
}

/// Common random numbers, on an episode-like objective: each seed has its own difficulty
/// (a level shift) and its own optimum. At the optimum of the mean the true gradient is zero,
/// so the estimate's spread is all noise. With shared seeds the level shifts cancel in
/// `f⁺ − f⁻` and only the (small) seed-dependence of the slope remains: by hand the variance of
/// the first component is ~0.52 without CRN and ~0.015 with it (measured: printed below).
#[test]
fn common_random_numbers_cut_gradient_variance() {
    let c = [1.0, -2.0, 0.5, 3.0];
    let episodic = |theta: &[f64], seeds: &[u64]| {
        seeds
            .iter()
            .map(|&s| {
                let dist: f64 = (0..4)
                    .map(|k| (theta[k] - c[k] - 0.3 * luck(s.wrapping_add(k as u64 + 1))).powi(2))
                    .sum();
                0.5 * luck(s) - dist
            })
            .sum::<f64>()
            / seeds.len() as f64
    };
    let spread = |crn: bool| {
        let cfg = SpsaConfig {
            common_random_numbers: crn,
            perturbations: 1,
            delta0: 0.05,
            gamma: 0.0,
            ..SpsaConfig::default()
        };
        let mut s = SpsaState::new(c.to_vec(), cfg.bounds, 11);
        let g: Vec<f64> = (0..400)
            .map(|_| gradient(&cfg, &mut s, &Parallel(episodic)).unwrap().0[0])
            .collect();
        let mean = g.iter().sum::<f64>() / g.len() as f64;
        g.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (g.len() - 1) as f64
    };
    let (with, without) = (spread(true), spread(false));
    println!(
        "gradient variance: with CRN {with:.4}, without {without:.4}, ratio {:.1}",
        without / with
    );
    assert!(without > 10.0 * with, "with CRN {with}, without {without}");
}

#[test]
fn reinitialisation_is_bounded_by_the_rule() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let stage1 = |len: usize| (0..len).map(|i| i as f64 + 20.0).collect::<Vec<f64>>();
    let w = initial_head(stage1(33 * 512), 512, HeadInit::FanIn, &mut rng);
    let b = 1.0 / 512f64.sqrt();
    assert!(w.iter().all(|x| x.abs() <= b));
    assert!(w.iter().any(|x| x.abs() > 0.9 * b), "fills the range");
    let w = initial_head(stage1(100), 10, HeadInit::ParamCount, &mut rng);
    assert!(w.iter().all(|x| x.abs() <= 0.1));
    let before = rng.clone();
    assert_eq!(
        initial_head(stage1(7), 3, HeadInit::Stage1, &mut rng),
        stage1(7)
    );
    assert_eq!(rng, before, "a warm start draws nothing");
}

#[test]
fn bad_settings_are_named() {
    let e = SpsaConfig {
        delta0: 0.0,
        ..SpsaConfig::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(e.contains("delta0"));
    assert!(
        SpsaConfig {
            bounds: (1.0, -1.0),
            ..SpsaConfig::default()
        }
        .validate()
        .is_err()
    );
}
