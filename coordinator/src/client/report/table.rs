//! The report as text: report.md (tables and embedded plots), report.csv (every success cell, overall and per
//! task) and the summary printed to the terminal.

use super::{Cell, Report, Row};
use std::fmt::Write;

const DASH: &str = "—";

/// "92.0% [88.1, 94.7]".
pub fn pct_ci(c: &Cell) -> String {
    format!(
        "{:.1}% [{:.1}, {:.1}]",
        100.0 * c.success,
        100.0 * c.lo,
        100.0 * c.hi
    )
}

/// The kitchen's nine object joints: the first nine of its 15 object DoFs (the kettle's six pose values follow).
const JOINT_NAMES: &[&str] = cacti_core::catalog::OBJECT_DOF_NAMES.split_at(9).0;

fn cell_text(c: &Option<Cell>) -> String {
    c.as_ref().map(pct_ci).unwrap_or_else(|| DASH.into())
}

fn n_text(c: &Option<Cell>) -> String {
    match c {
        Some(c) if c.jobs_done < c.jobs_total => {
            format!("{} ({} of {} jobs)", c.episodes, c.jobs_done, c.jobs_total)
        }
        Some(c) => c.episodes.to_string(),
        None => DASH.into(),
    }
}

fn paper_text(r: &Row, held_out: bool) -> String {
    match &r.paper {
        Some(p) => format!("{:.1}%", if held_out { p.held_out } else { p.train }),
        None => DASH.into(),
    }
}

fn loss_text(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.4}")).unwrap_or_else(|| DASH.into())
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian.
fn civil(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// "2025-01-31 12:00:05 UTC" (or "—" for 0).
pub fn utc(ms: u64) -> String {
    if ms == 0 {
        return DASH.into();
    }
    let s = (ms / 1000) as i64;
    let (y, m, d) = civil(s.div_euclid(86_400));
    let t = s.rem_euclid(86_400);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02} UTC",
        t / 3600,
        t / 60 % 60,
        t % 60
    )
}

/// "1 h 02 min", "3 min 05 s", "12.3 s".
pub fn duration(s: f64) -> String {
    if !s.is_finite() {
        return DASH.into();
    }
    if s < 60.0 {
        return format!("{s:.1} s");
    }
    let t = s.round() as u64;
    if t < 3600 {
        format!("{} min {:02} s", t / 60, t % 60)
    } else {
        format!("{} h {:02} min", t / 3600, t / 60 % 60)
    }
}

pub fn bytes(b: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| DASH.into())
}

fn md_table(out: &mut String, head: &[&str], rows: &[Vec<String>]) {
    let _ = writeln!(out, "| {} |", head.join(" | "));
    let _ = writeln!(
        out,
        "|{}",
        head.iter()
            .enumerate()
            .map(|(i, _)| if i == 0 { "---|" } else { "---:|" })
            .collect::<String>()
    );
    for r in rows {
        let _ = writeln!(out, "| {} |", r.join(" | "));
    }
    out.push('\n');
}

/// Whether some row was evaluated on validation layouts (the table then has their columns).
fn with_validation(r: &Report) -> bool {
    r.table.iter().any(|x| x.validation.is_some())
}

fn main_head(r: &Report) -> Vec<&'static str> {
    let mut h = MAIN_HEAD.to_vec();
    if with_validation(r) {
        h.extend(["validation success [95% CI]", "n"]);
    }
    h
}

fn main_rows(r: &Report) -> Vec<Vec<String>> {
    let val = with_validation(r);
    r.table
        .iter()
        .map(|row| {
            let mut cells = vec![
                row.variant.clone(),
                row.method.label().to_string(),
                row.train_layouts.to_string(),
                cell_text(&row.train),
                n_text(&row.train),
                paper_text(row, false),
                cell_text(&row.held_out),
                n_text(&row.held_out),
                paper_text(row, true),
            ];
            if val {
                cells.extend([cell_text(&row.validation), n_text(&row.validation)]);
            }
            cells
        })
        .collect()
}

const MAIN_HEAD: [&str; 9] = [
    "variant",
    "method",
    "train layouts",
    "train success [95% CI]",
    "n",
    "paper train",
    "held-out success [95% CI]",
    "n",
    "paper held-out",
];

fn short_pct(c: &Option<Cell>) -> String {
    match c {
        Some(c) => format!("{:.0}% ({}/{})", 100.0 * c.success, c.successes, c.episodes),
        None => DASH.into(),
    }
}

fn r2_text(r2: Option<f64>) -> String {
    r2.map_or(DASH.into(), |v| format!("{v:.3}"))
}

/// Policies on recorded demonstrations: no simulator to roll them out in, so their actions are scored against the
/// operator's on the held-out episodes.
fn offline_section(o: &mut String, r: &Report) {
    let _ = writeln!(
        o,
        "## Offline evaluation (recorded demonstrations)
"
    );
    let _ = writeln!(
        o,
        "**Offline**: no rollouts. Each policy's actions on the held-out recorded episodes (never trained on) against \
         the operator's: mean squared error per action value, and r² = 1 - SSE/SST with SST about each task's own \
         mean held-out action (0: no better than that mean; 1: exact). The blind control reads the task and the \
         robot's state alone: the floor the cameras must beat. Not a success rate.\n"
    );
    let rows: Vec<Vec<String>> = r
        .offline
        .iter()
        .map(|v| {
            vec![
                v.variant.clone(),
                v.method.clone(),
                v.episodes.to_string(),
                v.steps.to_string(),
                format!("{:.5}", v.mse),
                r2_text(v.r2),
            ]
        })
        .collect();
    md_table(
        o,
        &[
            "variant",
            "reads",
            "held-out episodes",
            "steps",
            "action mse",
            "action r²",
        ],
        &rows,
    );
    let tasks: Vec<&str> = r.offline[0].per_task.iter().map(|t| t.0.as_str()).collect();
    let mut head = vec!["task", "held-out episodes"];
    let names: Vec<String> = r
        .offline
        .iter()
        .map(|v| format!("{} mse / r²", v.variant))
        .collect();
    head.extend(names.iter().map(String::as_str));
    let rows: Vec<Vec<String>> = tasks
        .iter()
        .map(|task| {
            let mut cells = vec![task.to_string()];
            let eps = r.offline[0]
                .per_task
                .iter()
                .find(|t| t.0 == *task)
                .map_or(0, |t| t.1);
            cells.push(eps.to_string());
            for v in &r.offline {
                cells.push(match v.per_task.iter().find(|t| t.0 == *task) {
                    Some(t) => format!("{:.5} / {}", t.2, r2_text(t.3)),
                    None => DASH.into(),
                });
            }
            cells
        })
        .collect();
    let _ = writeln!(
        o,
        "Per task:
"
    );
    md_table(o, &head, &rows);
}

/// The campaign's own stages and its imported demonstrations.
fn stage_sections(o: &mut String, r: &Report) {
    if !r.imports.is_empty() {
        let _ = writeln!(o, "## Recorded demonstrations (stage 1)\n");
        let _ = writeln!(
            o,
            "Episodes of a LeRobot dataset imported as stage 1, each checked (length, frame sizes, vector lengths, \
             finite values); a refused episode is named with its field.\n"
        );
        let rows: Vec<Vec<String>> = r
            .imports
            .iter()
            .map(|i| {
                vec![
                    i.source.clone(),
                    i.imported.to_string(),
                    i.held_out.to_string(),
                    i.frames.to_string(),
                    i.refused.to_string(),
                    if i.first_refusals.is_empty() {
                        DASH.into()
                    } else {
                        i.first_refusals.join("; ")
                    },
                ]
            })
            .collect();
        md_table(
            o,
            &[
                "source",
                "imported",
                "held out",
                "frames",
                "refused",
                "first refusals",
            ],
            &rows,
        );
    }
    if !r.offline.is_empty() {
        offline_section(o, r);
    }
    if !r.exec.is_empty() {
        let _ = writeln!(o, "## The campaign's own stages ([[exec]])\n");
        let _ = writeln!(
            o,
            "Each stage's jobs, their outputs, and the numbers its command wrote to `CACTI_RESULT` (the first \
             jobs; every figure is also in `coordinator jobs --json` and the metrics table).\n"
        );
        let rows: Vec<Vec<String>> = r
            .exec
            .iter()
            .map(|e| {
                let results = e
                    .results
                    .iter()
                    .map(|(i, nums)| {
                        let kv: Vec<String> = nums
                            .iter()
                            .map(|(k, v)| match v.fract() == 0.0 && v.abs() < 1e15 {
                                true => format!("{k} {}", *v as i64),
                                false => format!("{k} {v:.4}"),
                            })
                            .collect();
                        format!("#{i}: {}", kv.join(", "))
                    })
                    .collect::<Vec<_>>()
                    .join("; ");
                vec![
                    e.stage.clone(),
                    e.jobs.to_string(),
                    e.succeeded.to_string(),
                    e.failed.to_string(),
                    format!("{} ({})", e.outputs, bytes_text(e.output_bytes)),
                    if results.is_empty() {
                        DASH.into()
                    } else {
                        results
                    },
                ]
            })
            .collect();
        md_table(
            o,
            &["stage", "jobs", "succeeded", "failed", "outputs", "results"],
            &rows,
        );
    }
}

fn bytes_text(b: u64) -> String {
    match b {
        b if b >= 1 << 30 => format!("{:.1} GiB", b as f64 / (1u64 << 30) as f64),
        b if b >= 1 << 20 => format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64),
        b if b >= 1 << 10 => format!("{:.1} KiB", b as f64 / 1024.0),
        b => format!("{b} B"),
    }
}

/// The policies' final BC losses (`what` the loss is).
/// The layouts column is left out for recorded demonstrations (they have none).
fn loss_table(o: &mut String, r: &Report, what: &str) {
    let layouts = r.imports.is_empty();
    let losses: Vec<Vec<String>> = r
        .table
        .iter()
        .filter(|x| x.final_train_loss.is_some())
        .map(|x| {
            let mut row = vec![x.variant.clone()];
            if layouts {
                row.push(x.train_layouts.to_string());
            }
            row.extend([loss_text(x.final_train_loss), loss_text(x.final_val_loss)]);
            row
        })
        .collect();
    if !losses.is_empty() {
        let _ = writeln!(o, "Final BC losses ({what}):\n");
        let head: &[&str] = if layouts {
            &["variant", "train layouts", "train loss", "val loss"]
        } else {
            &["variant", "train loss", "val loss"]
        };
        md_table(o, head, &losses);
    }
}

pub fn markdown(r: &Report) -> String {
    let mut o = String::new();
    let c = &r.campaign;
    let _ = writeln!(o, "# Campaign report: {}\n", c.name);
    let _ = writeln!(
        o,
        "Campaign `{}`, state **{}**. Created {}, first lease {}, finished {}; wall time {}{}.\n",
        c.id,
        c.state,
        utc(c.created_unix_ms),
        utc(c.started_unix_ms),
        utc(c.finished_unix_ms),
        c.wall_seconds.map(duration).unwrap_or_else(|| DASH.into()),
        if c.finished_unix_ms == 0 && c.wall_seconds.is_some() {
            " so far"
        } else {
            ""
        }
    );
    if !r.missing.is_empty() {
        let _ = writeln!(o, "## Not there yet\n");
        for m in &r.missing {
            let _ = writeln!(o, "- {m}");
        }
        o.push('\n');
    }
    if !r.warnings.is_empty() {
        let _ = writeln!(o, "## Warnings\n");
        for m in &r.warnings {
            let _ = writeln!(o, "- {m}");
        }
        o.push('\n');
    }

    if r.imports.is_empty() {
        let _ = writeln!(o, "## Success (the shape of the paper's Table 1)\n");
        let _ = writeln!(
            o,
            "One multi-task policy per variant and number of training layouts per task, rolled out on its training layouts \
             and on held-out layouts (re-sampled colour, lighting and texture each episode). Success in % with the 95% Wilson \
             interval; n = episodes. Paper: CACTI Table 1 (Sim 10 / 50 / 100), beside the rows whose method is the paper's (by the input and the encoder's weights, not the name); its other rows are not in it.\n"
        );
        if r.table.is_empty() {
            let _ = writeln!(o, "No policy variants yet.\n");
        } else {
            md_table(&mut o, &main_head(r), &main_rows(r));
            loss_table(&mut o, r, "MSE on the expert's action");
            let readings: Vec<Vec<String>> = r
                .table
                .iter()
                .filter_map(|x| {
                    let r2 = x.dof_r2.as_ref()?;
                    let mut row = vec![x.variant.clone(), x.train_layouts.to_string()];
                    let smoothed = x.dof_r2_smoothed.as_ref();
                    row.extend((0..JOINT_NAMES.len()).map(|j| {
                        match (r2.get(j), smoothed.and_then(|s| s.get(j))) {
                            (Some(v), Some(s)) if v.is_finite() && s.is_finite() => {
                                format!("{v:.2} → {s:.2}")
                            }
                            (Some(v), _) if v.is_finite() => format!("{v:.2}"),
                            _ => DASH.into(),
                        }
                    }));
                    Some(row)
                })
                .collect();
            if !readings.is_empty() {
                let _ = writeln!(
                    o,
                    "How well the cameras read each object joint (`estimated-state` policies: r^2 of the calibrated \
                     estimate on the policy's training rows; `a → b`: b once filtered along the episode, \
                     `filter = \"ema\"` or `\"contact\"`):\n"
                );
                let mut head = vec!["variant", "train layouts"];
                head.extend_from_slice(JOINT_NAMES);
                md_table(&mut o, &head, &readings);
            }
        }
    } else {
        // recorded demonstrations: no rollouts, so no success table (the offline section scores the policies)
        loss_table(&mut o, r, "MSE on the recorded actions");
    }
    stage_sections(&mut o, r);
    if !r.encoders.is_empty() {
        let _ = writeln!(o, "## Encoders\n");
        let _ = writeln!(
            o,
            "Every encoder the campaign's jobs applied, and where its weights came from (an `exec` stage's: the \
             campaign's own training code, its output file and job). Dim: values per camera; weights sha256: of \
             the weights the embedding jobs loaded.\n"
        );
        let rows: Vec<Vec<String>> = r
            .encoders
            .iter()
            .map(|e| {
                vec![
                    e.name.clone(),
                    e.arch.clone(),
                    e.readout.clone(),
                    e.dim.map_or_else(|| DASH.into(), |d| d.to_string()),
                    e.weights.clone(),
                    if e.weights_sha256.is_empty() {
                        DASH.into()
                    } else {
                        e.weights_sha256.join(", ")
                    },
                ]
            })
            .collect();
        md_table(
            &mut o,
            &[
                "encoder",
                "arch",
                "readout",
                "dim",
                "weights",
                "weights sha256",
            ],
            &rows,
        );
    }
    if !r.probes.is_empty() {
        let _ = writeln!(
            o,
            "## Encoder probes
"
        );
        let _ = writeln!(
            o,
            "How well a linear (ridge) probe reads each object joint off an encoder's embeddings, r^2 on episodes \
             the probe was not fitted on: `across / within` episodes (within: each episode's mean removed, what a \
             task's moving joint leaves; a joint set once per episode has nothing within). A policy on an encoder \
             that cannot read a joint cannot act on it.\n"
        );
        let r2 = |v: Option<&Option<f64>>| match v {
            Some(Some(x)) => format!("{x:.2}"),
            _ => DASH.into(),
        };
        let rows: Vec<Vec<String>> = r
            .probes
            .iter()
            .map(|p| {
                let mut row = vec![
                    p.encoder.clone(),
                    format!(
                        "{} / {}",
                        r2(Some(&p.mean_across)),
                        r2(Some(&p.mean_within))
                    ),
                ];
                row.extend(
                    (0..JOINT_NAMES.len())
                        .map(|j| format!("{} / {}", r2(p.across.get(j)), r2(p.within.get(j)))),
                );
                row
            })
            .collect();
        let mut head = vec!["encoder", "mean"];
        head.extend_from_slice(JOINT_NAMES);
        md_table(&mut o, &head, &rows);
    }
    embed(&mut o, r, "success_", "Success per task and variant");

    if !r.per_task.is_empty() {
        let _ = writeln!(o, "## Success per task\n");
        let mut sizes: Vec<u64> = r.per_task.iter().map(|t| t.train_layouts).collect();
        sizes.sort();
        sizes.dedup();
        for l in sizes {
            let vs: Vec<&String> = r
                .variants
                .iter()
                .filter(|v| {
                    r.per_task
                        .iter()
                        .any(|t| &&t.variant == v && t.train_layouts == l)
                })
                .collect();
            let mut tasks: Vec<&String> = r
                .per_task
                .iter()
                .filter(|t| t.train_layouts == l)
                .map(|t| &t.task)
                .collect();
            tasks.dedup();
            let _ = writeln!(
                o,
                "{l} training layouts per task: success % (successes/episodes), train / held-out.\n"
            );
            let mut head = vec!["task".to_string()];
            for v in &vs {
                head.push(format!("{v} train"));
                head.push(format!("{v} held-out"));
            }
            let rows: Vec<Vec<String>> = tasks
                .iter()
                .map(|t| {
                    let mut row = vec![t.to_string()];
                    for v in &vs {
                        let x = r
                            .per_task
                            .iter()
                            .find(|x| &&x.task == t && &&x.variant == v && x.train_layouts == l);
                        row.push(short_pct(&x.and_then(|x| x.train.clone())));
                        row.push(short_pct(&x.and_then(|x| x.held_out.clone())));
                    }
                    row
                })
                .collect();
            let head: Vec<&str> = head.iter().map(String::as_str).collect();
            md_table(&mut o, &head, &rows);
        }
    }

    let _ = writeln!(o, "## The expert filter (stage 1)\n");
    let e = &r.experts;
    if e.all.total == 0 {
        let _ = writeln!(o, "No `train_expert` jobs in this campaign.\n");
    } else {
        let _ = writeln!(
            o,
            "Accepted: the expert's success on its final evaluation episodes reached the filter. Medians over the \
             experts that finished; core-seconds over every attempt.\n"
        );
        let rows: Vec<Vec<String>> = e
            .tasks
            .iter()
            .chain(std::iter::once(&e.all))
            .map(|t| {
                vec![
                    if t.task == "all" {
                        "**all**".into()
                    } else {
                        t.task.clone()
                    },
                    format!("{}/{}", t.accepted, t.total),
                    if t.finished < t.total {
                        format!("{} of {}", t.finished, t.total)
                    } else {
                        t.finished.to_string()
                    },
                    t.median_success
                        .map(|x| format!("{:.1}%", 100.0 * x))
                        .unwrap_or_else(|| DASH.into()),
                    opt(t.median_core_seconds, 1),
                    format!("{:.0}", t.core_seconds),
                ]
            })
            .collect();
        md_table(
            &mut o,
            &[
                "task",
                "accepted/total",
                "finished",
                "median success",
                "median core-s",
                "core-s",
            ],
            &rows,
        );
    }
    embed(&mut o, r, "expert_curves", "Experts' learning curves");

    let _ = writeln!(o, "## Compute per stage\n");
    let _ = writeln!(
        o,
        "core-s: the jobs' own CPU accounting (sum of `core_seconds` in their results); busy slot-s: the time worker \
         slots held the stage's jobs (— where the jobs report no core-seconds); bytes: the artifacts the stage's jobs stored.\n"
    );
    let rows: Vec<Vec<String>> = r
        .compute
        .iter()
        .chain(std::iter::once(&r.compute_total))
        .map(|s| {
            vec![
                if s.stage == "all" {
                    "**all**".into()
                } else {
                    s.stage.clone()
                },
                s.jobs.to_string(),
                s.succeeded.to_string(),
                s.failed.to_string(),
                s.skipped.to_string(),
                s.unfinished.to_string(),
                if s.core_seconds_jobs == 0 {
                    DASH.into()
                } else {
                    format!("{:.0}", s.core_seconds)
                },
                format!("{:.0}", s.busy_seconds),
                bytes(s.bytes),
            ]
        })
        .collect();
    md_table(
        &mut o,
        &[
            "stage",
            "jobs",
            "succeeded",
            "failed",
            "skipped",
            "unfinished",
            "core-s",
            "busy slot-s",
            "bytes stored",
        ],
        &rows,
    );
    embed(&mut o, r, "bc_loss", "BC loss curves");
    embed(&mut o, r, "moco_loss", "MoCo loss curves");
    if r.table
        .iter()
        .any(|x| x.train.is_some() || x.held_out.is_some())
    {
        let _ = writeln!(o, "## Evaluated episodes\n");
        embed(&mut o, r, "episodes", "Evaluated episodes");
        let without: Vec<String> = r
            .variants
            .iter()
            .filter(|v| !r.plot_data.episodes.iter().any(|e| &e.variant == *v))
            .map(|v| {
                if v == "state" {
                    "`state` (a state-based policy renders nothing)".to_string()
                } else {
                    format!("`{v}`")
                }
            })
            .collect();
        if !without.is_empty() {
            let _ = writeln!(o, "No recorded episode for {}.\n", without.join(", "));
        }
    }
    o
}

/// Embeds the plots whose file name starts with `prefix`.
fn embed(o: &mut String, r: &Report, prefix: &str, alt: &str) {
    for p in r.plots.iter().filter(|p| p.starts_with(prefix)) {
        let _ = writeln!(o, "![{alt}]({p})\n");
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// One line per success cell: the overall rows (task `all`) and the per-task rows.
pub fn csv(r: &Report) -> String {
    let mut o = String::from(
        "variant,train_layouts,task,split,successes,episodes,success,ci_lo,ci_hi,sim_errors,jobs_done,jobs_total,paper_success\n",
    );
    let mut line = |v: &str, l: u64, t: &str, split: &str, c: &Option<Cell>, paper: Option<f64>| {
        let paper = paper
            .map(|p| format!("{:.4}", p / 100.0))
            .unwrap_or_default();
        match c {
            Some(c) => {
                let _ = writeln!(
                    o,
                    "{},{l},{},{split},{},{},{:.6},{:.6},{:.6},{},{},{},{paper}",
                    csv_field(v),
                    csv_field(t),
                    c.successes,
                    c.episodes,
                    c.success,
                    c.lo,
                    c.hi,
                    c.sim_errors,
                    c.jobs_done,
                    c.jobs_total
                );
            }
            None => {
                let _ = writeln!(
                    o,
                    "{},{l},{},{split},,,,,,,,,{paper}",
                    csv_field(v),
                    csv_field(t)
                );
            }
        }
    };
    for row in &r.table {
        let p = row.paper.as_ref();
        line(
            &row.variant,
            row.train_layouts,
            "all",
            "train",
            &row.train,
            p.map(|p| p.train),
        );
        line(
            &row.variant,
            row.train_layouts,
            "all",
            "held_out",
            &row.held_out,
            p.map(|p| p.held_out),
        );
    }
    for t in &r.per_task {
        line(
            &t.variant,
            t.train_layouts,
            &t.task,
            "train",
            &t.train,
            None,
        );
        line(
            &t.variant,
            t.train_layouts,
            &t.task,
            "held_out",
            &t.held_out,
            None,
        );
    }
    o
}

/// The paper-shaped table, aligned for a terminal, with what is missing under it.
pub fn terminal(r: &Report) -> String {
    let mut o = String::new();
    let c = &r.campaign;
    let _ = writeln!(
        o,
        "campaign {} ({}), {}, wall {}",
        c.name,
        &c.id[..c.id.len().min(12)],
        c.state,
        c.wall_seconds.map(duration).unwrap_or_else(|| DASH.into())
    );
    if r.table.is_empty() {
        let _ = writeln!(o, "no policy variants yet");
    } else {
        let head: Vec<String> = main_head(r).iter().map(|s| s.to_string()).collect();
        let rows = main_rows(r);
        let widths: Vec<usize> = (0..head.len())
            .map(|i| {
                rows.iter()
                    .map(|row| row[i].chars().count())
                    .chain(std::iter::once(head[i].chars().count()))
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let fmt_row = |row: &[String]| {
            row.iter()
                .enumerate()
                .map(|(i, s)| {
                    let pad = widths[i].saturating_sub(s.chars().count());
                    if i < 2 {
                        format!("{s}{}", " ".repeat(pad))
                    } else {
                        format!("{}{s}", " ".repeat(pad))
                    }
                })
                .collect::<Vec<_>>()
                .join("  ")
        };
        let _ = writeln!(o, "{}", fmt_row(&head));
        for row in &rows {
            let _ = writeln!(o, "{}", fmt_row(row));
        }
    }
    let e = &r.experts.all;
    if e.total > 0 {
        let _ = writeln!(
            o,
            "experts: {}/{} accepted, median success {}, median {} core-s",
            e.accepted,
            e.total,
            e.median_success
                .map(|x| format!("{:.1}%", 100.0 * x))
                .unwrap_or_else(|| DASH.into()),
            opt(e.median_core_seconds, 1)
        );
    }
    let t = &r.compute_total;
    let _ = writeln!(
        o,
        "compute: {:.0} core-s, {:.0} busy slot-s, {} stored",
        t.core_seconds,
        t.busy_seconds,
        bytes(t.bytes)
    );
    for m in r.missing.iter().chain(&r.warnings) {
        let _ = writeln!(o, "note: {m}");
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_and_sizes() {
        assert_eq!(utc(0), DASH);
        assert_eq!(utc(951_782_400_000), "2000-02-29 00:00:00 UTC");
        assert_eq!(utc(1_700_000_000_123), "2023-11-14 22:13:20 UTC");
        assert_eq!(duration(3725.0), "1 h 02 min");
        assert_eq!(duration(65.0), "1 min 05 s");
        assert_eq!(bytes(1536), "1.5 KiB");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
    }
}
