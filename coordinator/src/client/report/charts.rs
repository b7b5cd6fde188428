//! The report's PNG plots, drawn from a [`Report`] with the raster canvas in [`super::plot`]. A plot with no data
//! is not written; the names of those written come back (report.md embeds them).

use super::plot::{
    BarChart, BarPanel, LineChart, PALETTE, Rgb, Series, StripRow, Stroke, bar_chart, frame_strip,
    line_chart,
};
use super::{Report, median_curve};
use std::path::Path;

/// A variant's colour, the same in every plot.
pub fn variant_color(variants: &[String], v: &str) -> Rgb {
    let fixed = match v {
        "state" => Some(PALETTE[0]),
        "in-domain" => Some(PALETTE[1]),
        "out-of-domain" => Some(PALETTE[2]),
        "no-augmentation" => Some(PALETTE[3]),
        "random" => Some(PALETTE[6]),
        _ => None,
    };
    fixed.unwrap_or_else(|| {
        let others = [PALETTE[4], PALETTE[5], PALETTE[7]];
        let i = variants.iter().position(|x| x == v).unwrap_or(0);
        others[i % others.len()]
    })
}

/// The frame columns of an episode strip: every 5th step, fewer when the episode is long (at most `max_cols`),
/// and always the last.
pub fn strip_steps(steps: usize, max_cols: usize) -> Vec<usize> {
    if steps == 0 {
        return Vec::new();
    }
    let every = 5usize.max(steps.div_ceil(max_cols.max(2) - 1));
    let mut v: Vec<usize> = (0..steps).step_by(every).collect();
    if v.last() != Some(&(steps - 1)) {
        v.push(steps - 1);
    }
    v
}

pub fn write_all(r: &Report, dir: &Path) -> Result<Vec<String>, String> {
    let mut written = Vec::new();
    let mut save = |name: String, c: super::plot::Canvas| -> Result<(), String> {
        c.save(&dir.join(&name))?;
        written.push(name);
        Ok(())
    };

    // success per task per variant, one chart per number of training layouts
    let mut sizes: Vec<u64> = r.per_task.iter().map(|t| t.train_layouts).collect();
    sizes.sort();
    sizes.dedup();
    for l in sizes {
        let rows: Vec<_> = r.per_task.iter().filter(|t| t.train_layouts == l).collect();
        let mut tasks: Vec<String> = rows.iter().map(|t| t.task.clone()).collect();
        tasks.sort();
        tasks.dedup();
        let vs: Vec<String> = r
            .variants
            .iter()
            .filter(|v| rows.iter().any(|t| &&t.variant == v))
            .cloned()
            .collect();
        let value = |t: &str, v: &str, held: bool| {
            rows.iter()
                .find(|x| x.task == t && x.variant == v)
                .and_then(|x| (if held { &x.held_out } else { &x.train }).as_ref())
                .map(|c| c.success)
        };
        let panel = |held: bool, title: &str| BarPanel {
            title: title.into(),
            values: tasks
                .iter()
                .map(|t| vs.iter().map(|v| value(t, v, held)).collect())
                .collect(),
        };
        let chart = BarChart {
            title: format!(
                "{}: success per task, {l} training layouts per task",
                r.campaign.name
            ),
            groups: tasks.clone(),
            bars: vs
                .iter()
                .map(|v| (v.clone(), variant_color(&r.variants, v)))
                .collect(),
            panels: vec![
                panel(false, "training layouts"),
                panel(true, "held-out layouts"),
            ],
        };
        let width = (tasks.len() * (vs.len() * 8 + 12) + 80).clamp(640, 1800);
        save(format!("success_{l}.png"), bar_chart(&chart, width, 200))?;
    }

    // experts' learning curves
    let d = &r.plot_data;
    if !d.expert_curves.is_empty() {
        let n = d.expert_curves.len();
        let alpha = (6.0 / n as f32).clamp(0.06, 0.5);
        let mut series: Vec<Series> = d
            .expert_curves
            .iter()
            .map(|c| Series {
                label: None,
                points: c.clone(),
                stroke: Stroke {
                    alpha,
                    ..Stroke::solid(PALETTE[0], 1)
                },
            })
            .collect();
        series.push(Series {
            label: Some(format!("median of {n} experts")),
            points: median_curve(&d.expert_curves),
            stroke: Stroke::solid([0, 0, 0], 3),
        });
        let chart = LineChart {
            title: format!("{}: experts' evaluation success", r.campaign.name),
            x_label: "NPG iteration (over all attempts)".into(),
            y_label: "eval success".into(),
            log_y: false,
            y_range: Some((0.0, 1.0)),
            series,
            note: Some(
                "faint: one expert; bold: median (a stopped expert keeps its last value)".into(),
            ),
            integer_x: true,
        };
        save("expert_curves.png".into(), line_chart(&chart, 720, 420))?;
    }

    // BC loss curves
    if !d.bc.is_empty() {
        let sizes: std::collections::BTreeSet<u64> = d.bc.iter().map(|b| b.1).collect();
        let mut series = Vec::new();
        for (v, l, train, val) in &d.bc {
            let col = variant_color(&r.variants, v);
            let name = if sizes.len() > 1 {
                format!("{v} ({l})")
            } else {
                v.clone()
            };
            // the largest size is drawn widest, so a sweep reads from thin to thick
            let width = if Some(l) == sizes.iter().next_back() {
                2
            } else {
                1
            };
            series.push(Series {
                label: Some(format!("{name} train")),
                points: train
                    .iter()
                    .enumerate()
                    .map(|(e, y)| ((e + 1) as f64, *y))
                    .collect(),
                stroke: Stroke::solid(col, width),
            });
            let val_pts: Vec<(f64, f64)> = val
                .iter()
                .enumerate()
                .filter_map(|(e, y)| y.map(|y| ((e + 1) as f64, y)))
                .collect();
            if !val_pts.is_empty() {
                series.push(Series {
                    label: Some(format!("{name} val")),
                    points: val_pts,
                    stroke: Stroke {
                        dash: Some((6, 4)),
                        ..Stroke::solid(col, width)
                    },
                });
            }
        }
        let chart = LineChart {
            title: format!("{}: BC loss per variant", r.campaign.name),
            x_label: "epoch".into(),
            y_label: "MSE (log)".into(),
            log_y: true,
            y_range: None,
            series,
            note: Some("solid: training split; dashed: validation episodes".into()),
            integer_x: true,
        };
        save("bc_loss.png".into(), line_chart(&chart, 900, 420))?;
    }

    // MoCo loss curves
    if !d.moco.is_empty() {
        let series = d
            .moco
            .iter()
            .enumerate()
            .map(|(i, (name, losses))| Series {
                label: Some(name.clone()),
                points: losses
                    .iter()
                    .enumerate()
                    .map(|(e, y)| ((e + 1) as f64, *y))
                    .collect(),
                stroke: Stroke::solid(PALETTE[(i + 1) % PALETTE.len()], 2),
            })
            .collect();
        let chart = LineChart {
            title: format!("{}: MoCo loss per encoder", r.campaign.name),
            x_label: "epoch".into(),
            y_label: "InfoNCE loss (epoch mean)".into(),
            log_y: false,
            y_range: None,
            series,
            note: None,
            integer_x: true,
        };
        save("moco_loss.png".into(), line_chart(&chart, 720, 380))?;
    }

    // frames of one evaluated episode per variant
    if !d.episodes.is_empty() {
        let rows: Vec<StripRow> = d
            .episodes
            .iter()
            .filter(|e| e.steps > 0 && e.frames.len() >= e.steps * e.height * e.width * 3)
            .map(|e| {
                let fsz = e.height * e.width * 3;
                let cols = strip_steps(e.steps, 16);
                StripRow {
                    label: format!(
                        "{} ({} layouts) | {} layout {} | {} | {} | steps {}",
                        e.variant,
                        e.train_layouts,
                        e.task,
                        e.layout_seed,
                        e.split.replace('_', "-"),
                        if e.success { "success" } else { "failure" },
                        cols.iter()
                            .map(|s| s.to_string())
                            .collect::<Vec<_>>()
                            .join(",")
                    ),
                    frames: cols
                        .iter()
                        .map(|&s| &e.frames[s * fsz..(s + 1) * fsz])
                        .collect(),
                    width: e.width,
                    height: e.height,
                }
            })
            .collect();
        if !rows.is_empty() {
            let title = format!(
                "{}: one evaluated episode per variant (camera 0)",
                r.campaign.name
            );
            save("episodes.png".into(), frame_strip(&title, &rows, 96))?;
        }
    }
    Ok(written)
}
