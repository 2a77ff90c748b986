//! What `reproduce` writes for people: Tables 1–2 (and, over several seeds, the tables across
//! seeds and the paired contrasts) as Markdown, and the figures as SVG.

use std::fmt::Write as _;
use std::path::Path;

use super::seeds::{ArmRow, Contrast, Model, STAGE1, arm_label_of};
use super::{ExperimentError, Figure, Results, write};
use crate::plot;
use crate::train::ppo;
use crate::train::stage2::Optimizer;
use cptrl_risk::frontier::non_dominated;
use cptrl_risk::spread::Spread;

/// Tables 1 and 2 in the paper's layout, one pair per condition.
pub fn tables(r: &Results) -> String {
    let mut s = String::new();
    for cond in r.config.conditions.iter().map(|c| c.to_string()) {
        let _ = writeln!(
            s,
            "### Rewards, {cond} pedestrians (Table 1)\n\n| Method | Mean | Median | 0.01-quantile | CVaR_0.25 | CPT |\n| --- | --- | --- | --- | --- | --- |"
        );
        for row in r.rows.iter().filter(|x| x.condition == cond) {
            let (t, sc) = (&row.summary.rewards, &row.summary.scores);
            let _ = writeln!(
                s,
                "| {} | {:.3} ± {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                row.model, t.mean.mean, t.mean.se, t.median, t.q01, sc.cvar_25, sc.cpt
            );
        }
        let _ = writeln!(
            s,
            "\n### Behaviour, {cond} pedestrians (Table 2)\n\n| Method | Progress (m) | Time (s) | Velocity (m/s) | Success |\n| --- | --- | --- | --- | --- |"
        );
        for row in r.rows.iter().filter(|x| x.condition == cond) {
            let b = &row.summary.behaviour;
            let _ = writeln!(
                s,
                "| {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {:.3} ± {:.3} | {:.3} |",
                row.model,
                b.progress_m.mean,
                b.progress_m.se,
                b.time_s.mean,
                b.time_s.se,
                b.velocity_mps.mean,
                b.velocity_mps.se,
                b.success
            );
        }
        frontier(&mut s, &cond, r);
        across_seeds(&mut s, &cond, &r.across_seeds);
        contrasts(&mut s, &cond, &r.contrasts);
        if let Some((_, d)) = r.cpt_minus_avg.iter().find(|(c, _)| *c == cond) {
            let _ = writeln!(
                s,
                "\nCPT − AVG on the same seeds: mean {:+.4} (95 % CI {:+.4} … {:+.4}), median {:+.4} ({:+.4} … {:+.4}), 0.01-quantile {:+.4} ({:+.4} … {:+.4})\n",
                d.mean.mean,
                d.mean_ci.lo,
                d.mean_ci.hi,
                d.median,
                d.median_ci.lo,
                d.median_ci.hi,
                d.q01,
                d.q01_ci.lo,
                d.q01_ci.hi
            );
        }
        s.push('\n');
    }
    s
}

/// `0.486 (0.470 … 0.501)`: the mean across seeds and its t interval (the value alone for one
/// seed).
fn spread_cell(x: &Spread, signed: bool) -> String {
    let f = |v: f64| {
        if signed {
            format!("{v:+.3}")
        } else {
            format!("{v:.3}")
        }
    };
    match x.ci {
        Some(ci) => format!("{} ({} … {})", f(x.mean), f(ci.lo), f(ci.hi)),
        None => f(x.mean),
    }
}

/// Every model's mean against its tail, the non-dominated ones marked (the risk frontier).
fn frontier(s: &mut String, cond: &str, r: &Results) {
    let rows: Vec<_> = r.rows.iter().filter(|x| x.condition == cond).collect();
    let marks = |tail: fn(&super::Row) -> f64| {
        non_dominated(
            &rows
                .iter()
                .map(|x| (x.summary.rewards.mean.mean, tail(x)))
                .collect::<Vec<_>>(),
        )
    };
    let (q01, cvar) = (
        marks(|x| x.summary.rewards.q01),
        marks(|x| x.summary.scores.cvar_25),
    );
    let _ = writeln!(
        s,
        "\n### Risk frontier, {cond} pedestrians (✓: no other model has both a higher mean and a higher tail statistic)\n\n| Method | Mean | 0.01-quantile | CVaR_0.25 | Success | Frontier: mean/0.01-quantile | mean/CVaR_0.25 |\n| --- | --- | --- | --- | --- | --- | --- |"
    );
    let tick = |b: bool| if b { "✓" } else { "" };
    for (i, x) in rows.iter().enumerate() {
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} |",
            x.model,
            x.summary.rewards.mean.mean,
            x.summary.rewards.q01,
            x.summary.scores.cvar_25,
            x.summary.behaviour.success,
            tick(q01[i]),
            tick(cvar[i])
        );
    }
}

/// Each arm's statistics across seeds, when some arm has more than one.
fn across_seeds(s: &mut String, cond: &str, rows: &[ArmRow]) {
    let rows: Vec<&ArmRow> = rows.iter().filter(|r| r.condition == cond).collect();
    if rows.iter().all(|r| r.seeds.len() < 2) {
        return;
    }
    let _ = writeln!(
        s,
        "
### Across Stage 2 seeds, {cond} pedestrians (mean and 95 % t interval over seeds)

Within a run: a run's own uncertainty from its test episodes, averaged over the seeds (the
standard error of its mean; the width of its 0.01-quantile's bootstrap 95 % interval).

| Method | Seeds | Mean | Median | 0.01-quantile | CVaR_0.25 | CPT | Success | Within a run: mean SE / 0.01-quantile CI width |
| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.3} / {:.3} |",
            r.arm,
            r.seeds.len(),
            spread_cell(&r.mean, false),
            spread_cell(&r.median, false),
            spread_cell(&r.q01, false),
            spread_cell(&r.cvar_25, false),
            spread_cell(&r.cpt, false),
            spread_cell(&r.success, false),
            r.within_run.mean_se,
            r.within_run.q01_ci_width
        );
    }
}

/// The paired contrasts across seeds, when some contrast has more than one seed.
fn contrasts(s: &mut String, cond: &str, rows: &[Contrast]) {
    let rows: Vec<&Contrast> = rows.iter().filter(|r| r.condition == cond).collect();
    if rows.iter().all(|r| r.seeds.len() < 2) {
        return;
    }
    let _ = writeln!(
        s,
        "
### Paired contrasts per Stage 2 seed, {cond} pedestrians (mean over seed pairs and its 95 % t interval)

| Contrast | Seeds | Mean | Median | 0.01-quantile | CVaR_0.25 | CPT value | Seeds with the 0.01-quantile CI above 0 / below 0 |
| --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} − {} | {} | {} | {} | {} | {} | {} | {} / {} |",
            r.a,
            r.b,
            r.seeds.len(),
            spread_cell(&r.mean, true),
            spread_cell(&r.median, true),
            spread_cell(&r.q01, true),
            spread_cell(&r.cvar_25, true),
            r.cpt
                .as_ref()
                .map_or_else(|| "–".to_string(), |c| spread_cell(c, true)),
            r.q01_above,
            r.q01_below
        );
    }
}

pub(super) fn figures(
    r: &Results,
    out: &Path,
    models: &[Model],
    stage1_curve: &[ppo::CurvePoint],
    stage2_curves: &[(String, Vec<(f64, f64)>)],
    stage2_validation: &[(String, Vec<(f64, f64)>)],
) -> Result<(), ExperimentError> {
    let palette = Palette {
        labels: std::iter::once(STAGE1.to_string())
            .chain(r.config.arms().iter().map(|a| a.label()))
            .collect(),
        models,
    };
    stage1_figure(&palette, out, stage1_curve)?;
    let optimiser = match r.config.stage2.optimizer {
        Optimizer::Spsa => "SPSA + Adam",
        Optimizer::LikelihoodRatio => "likelihood ratio + Adam",
    };
    let stage2_figures = [
        (
            "fig3-stage2.svg",
            stage2_curves,
            "objective on the training episodes",
        ),
        (
            "fig3-stage2-validation.svg",
            stage2_validation,
            "objective on the validation seeds",
        ),
    ];
    for (file, curves, y_label) in stage2_figures {
        if curves.iter().all(|(_, p)| p.is_empty()) {
            continue;
        }
        let series: Vec<plot::Series<'_>> = curves
            .iter()
            .map(|(n, p)| plot::Series {
                name: n,
                points: p.clone(),
                colour: palette.colour(n),
            })
            .collect();
        let title = format!("Stage 2 ({optimiser})");
        let svg = plot::lines(&title, "update", y_label, &series);
        write(&out.join(file), svg.as_bytes())?;
    }
    for figure in &r.histograms {
        histogram_figure(&palette, out, figure)?;
    }
    Ok(())
}

/// Each arm keeps one colour across the figures: its place in the tables (a model of one seed
/// takes its arm's).
struct Palette<'a> {
    labels: Vec<String>,
    models: &'a [Model],
}

impl Palette<'_> {
    fn colour(&self, name: &str) -> usize {
        let arm = arm_label_of(self.models, name);
        self.labels.iter().position(|l| *l == arm).unwrap_or(0)
    }
}

/// Figure 2: Stage 1's mean episode reward over environment steps (none without a curve).
fn stage1_figure(
    palette: &Palette<'_>,
    out: &Path,
    curve: &[ppo::CurvePoint],
) -> Result<(), ExperimentError> {
    if curve.is_empty() {
        return Ok(());
    }
    let points: Vec<(f64, f64)> = curve
        .iter()
        .filter_map(|p| p.mean_reward.map(|m| (p.env_steps as f64, m)))
        .collect();
    let svg = plot::lines(
        "Stage 1 (PPO)",
        "environment steps",
        "mean episode reward",
        &[plot::Series {
            name: "PPO",
            points,
            colour: palette.colour(STAGE1),
        }],
    );
    write(&out.join("fig2-stage1.svg"), svg.as_bytes())
}

/// Figures 4 (reward) and 5 (another metric): each model's histogram on shared bins, as
/// fractions of its episodes.
fn histogram_figure(
    palette: &Palette<'_>,
    out: &Path,
    figure: &Figure,
) -> Result<(), ExperimentError> {
    let Figure {
        condition: cond,
        metric,
        models,
    } = figure;
    let series: Vec<plot::Series<'_>> = models
        .iter()
        .map(|(m, h)| {
            let total = h.counts.iter().sum::<u64>().max(1) as f64;
            let mut points: Vec<(f64, f64)> = h
                .edges
                .iter()
                .zip(&h.counts)
                .map(|(e, c)| (*e, *c as f64 / total))
                .collect();
            // The last bin closes at the last edge.
            if let Some(&last) = h.edges.last() {
                points.push((last, 0.0));
            }
            plot::Series {
                name: m,
                points,
                colour: palette.colour(m),
            }
        })
        .collect();
    let fig = if metric == "reward" { 4 } else { 5 };
    let svg = plot::steps(
        &format!("{metric}, {cond} pedestrians"),
        metric,
        "fraction of episodes",
        &series,
    );
    write(
        &out.join(format!("fig{fig}-{metric}-{cond}.svg")),
        svg.as_bytes(),
    )
}
