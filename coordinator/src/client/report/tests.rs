use super::*;
use serde_json::json;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 5e-4
}

#[test]
fn wilson_known_values() {
    let (lo, hi) = wilson(8, 10);
    assert!(close(lo, 0.490) && close(hi, 0.943), "{lo} {hi}");
    let (lo, hi) = wilson(0, 10);
    assert!(lo == 0.0 && close(hi, 0.2775), "{lo} {hi}");
    let (lo, hi) = wilson(10, 10);
    assert!(close(lo, 0.7225) && hi == 1.0, "{lo} {hi}");
    let (lo, hi) = wilson(50, 100);
    assert!(close(lo, 0.404) && close(hi, 0.596), "{lo} {hi}");
    assert_eq!(wilson(0, 0), (0.0, 1.0));
}

fn stage(name: &str, total: u64, succeeded: u64) -> pb::StageCounts {
    pb::StageCounts {
        name: name.into(),
        total,
        succeeded,
        blocked: total - succeeded,
        busy_seconds: 10.0 * succeeded as f64,
        ..Default::default()
    }
}

fn job(id: &str, kind: &str, stage: &str, params: Value, result: Value) -> JobRecord {
    JobRecord {
        id: id.into(),
        kind: kind.into(),
        stage: stage.into(),
        state: "succeeded".into(),
        gate: String::new(),
        params,
        result,
        artifact_bytes: 1000,
    }
}

/// A `train_bc` job's parameters for each of the synthetic variants: the method each name suggests (the report
/// decides it from these, not from the name).
fn bc_params(v: &str, l: u64) -> Value {
    let enc =
        |name: &str, kind: &str| json!({"name": name, "arch": "small", "weights": {"kind": kind}});
    let (input, encoder, augmentation) = match v {
        "state" => ("state", Value::Null, true),
        "out-of-domain" => (
            "embeddings",
            json!({"name": "ood", "arch": "efficientnet_lite0",
                   "weights": {"kind": "pretrained", "uri": "weights:efficientnet-lite0"}}),
            true,
        ),
        "in-domain" => ("embeddings", enc("moco", "trained"), true),
        "random" => ("embeddings", enc("random", "random"), true),
        _ => ("embeddings", enc("moco", "trained"), false),
    };
    json!({"variant": v, "train_layouts": l, "input": input, "encoder": encoder, "augmentation": augmentation,
           "seed": 0})
}

const VARIANTS: [&str; 5] = [
    "no-augmentation",
    "random",
    "in-domain",
    "out-of-domain",
    "state",
];

/// A small finished campaign: 2 tasks x 2 layouts of experts, every variant at 10 layouts (state also at 50), two
/// eval jobs per (variant, size, split).
fn synthetic(with_eval: bool) -> ReportInput {
    let mut jobs = Vec::new();
    let mut curves = HashMap::new();
    for (k, (task, layout)) in [
        ("open-microwave", 1),
        ("open-microwave", 2),
        ("slide-cabinet", 1),
        ("slide-cabinet", 2),
    ]
    .into_iter()
    .enumerate()
    {
        let id = format!("expert{k}");
        let success = [0.85, 0.9, 0.95, 1.0][k];
        let mut j = job(
            &id,
            "train_expert",
            "collect",
            json!({"task": task, "layout_seed": layout, "seed": 0}),
            json!({"task": task, "layout_seed": layout, "seed": 0, "success": success, "accepted": success >= 0.9,
                   "iterations": 10, "attempts": 1, "core_seconds": 10.0 + k as f64, "wall_seconds": 5.0}),
        );
        j.gate = if success >= 0.9 {
            "accepted"
        } else {
            "rejected"
        }
        .into();
        jobs.push(j);
        curves.insert(
            id,
            json!((0..=10).map(|i| json!({"iteration": i, "attempt": 0, "mean_return": i, "train_success": null,
                "eval_success": if i % 5 == 0 { json!(i as f64 / 10.0 * success) } else { Value::Null }, "kl": 0.01,
                "core_seconds": i})).collect::<Vec<_>>()),
        );
    }
    jobs.push(job(
        "enc",
        "train_encoder",
        "compress",
        json!({"name": "moco", "arch": "resnet", "source": "shards"}),
        json!({"name": "moco", "final_loss": 2.0, "core_seconds": 100.0}),
    ));
    curves.insert("enc".into(), json!([5.0, 4.0, 3.0, 2.0]));
    jobs.push(job(
        "enc-ood",
        "train_encoder",
        "compress",
        json!({"name": "ood", "arch": "small", "source": "photos"}),
        json!({"name": "ood", "final_loss": 3.0, "core_seconds": 100.0}),
    ));
    let mut sizes: Vec<(&str, u64)> = VARIANTS.iter().map(|v| (*v, 10)).collect();
    sizes.push(("state", 50));
    for (v, l) in &sizes {
        let id = format!("bc-{v}-{l}");
        jobs.push(job(
            &id,
            "train_bc",
            "train",
            bc_params(v, *l),
            json!({"variant": v, "train_layouts": l, "final_train_loss": 0.01, "final_val_loss": 0.02, "epochs": 3,
                   "core_seconds": 50.0,
                   "dof_r2": match *v { "random" => json!([0.1, 0.2, 0.3, 0.4, 0.5, 0.83, 0.85, 0.59, 0.84, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
                                        "no-augmentation" => json!(vec![0.5; 15]), _ => json!(null) },
                   "dof_filter": if *v == "no-augmentation" { json!({"r2": vec![0.7; 15]}) } else { json!(null) }}),
        ));
        curves.insert(
            id,
            json!({"train": [1.0, 0.1, 0.01], "val": [1.5, null, 0.02]}),
        );
        if !with_eval {
            continue;
        }
        for split in ["train", "held_out"] {
            for shard in 0..2u64 {
                // 10 episodes per job: state at 10 layouts succeeds 8 + 9 of 20 on train
                let successes = if split == "train" { 8 + shard } else { 3 };
                let task = if shard == 0 {
                    "open-microwave"
                } else {
                    "slide-cabinet"
                };
                jobs.push(job(
                    &format!("eval-{v}-{l}-{split}-{shard}"),
                    "eval",
                    "eval",
                    json!({"variant": v, "train_layouts": l, "split": split, "episodes": 5,
                           "pairs": [{"task": task, "layout_seed": 1}, {"task": task, "layout_seed": 2}]}),
                    json!({"variant": v, "train_layouts": l, "split": split, "episodes": 10, "successes": successes,
                           "success": successes as f64 / 10.0, "sim_errors": 0, "steps": 100, "core_seconds": 20.0,
                           "pairs": [{"task": task, "layout_seed": 1, "episodes": 5, "successes": successes.min(5), "sim_errors": 0},
                                     {"task": task, "layout_seed": 2, "episodes": 5, "successes": successes - successes.min(5), "sim_errors": 0}]}),
                ));
            }
        }
    }
    let mut episodes = Vec::new();
    if with_eval {
        for v in VARIANTS {
            let (steps, h, w) = (23, 8, 12);
            episodes.push(Episode {
                job_id: format!("eval-{v}-10-held_out-0"),
                variant: v.into(),
                train_layouts: 10,
                split: "held_out".into(),
                task: "open-microwave".into(),
                layout_seed: 1,
                success: v == "state",
                steps,
                height: h,
                width: w,
                frames: (0..steps * h * w * 3).map(|i| (i % 251) as u8).collect(),
            });
        }
    }
    let n_eval = if with_eval {
        2 * 2 * sizes.len() as u64
    } else {
        0
    };
    let mut stages = vec![
        stage("collect", 4, 4),
        stage("augment", 4, 4),
        stage("compress", 1, 1),
        stage("train", sizes.len() as u64, sizes.len() as u64),
    ];
    if with_eval {
        stages.push(stage("eval", n_eval, n_eval));
    } else {
        stages.push(stage("eval", 8, 0));
    }
    ReportInput {
        campaign: pb::CampaignStatus {
            id: "abcdef0123456789".into(),
            name: "smoke".into(),
            state: if with_eval { "succeeded" } else { "running" }.into(),
            stages,
            created_unix_ms: 1_700_000_000_000,
            started_unix_ms: 1_700_000_001_000,
            finished_unix_ms: if with_eval { 1_700_000_601_000 } else { 0 },
        },
        jobs,
        curves,
        episodes,
        warnings: Vec::new(),
    }
}

#[test]
fn table_has_every_variant_with_the_papers_figures() {
    let r = build_report(synthetic(true));
    assert_eq!(
        r.variants,
        vec![
            "state",
            "out-of-domain",
            "in-domain",
            "random",
            "no-augmentation"
        ]
    );
    let keys: Vec<(&str, u64)> = r
        .table
        .iter()
        .map(|x| (x.variant.as_str(), x.train_layouts))
        .collect();
    assert_eq!(
        keys,
        vec![
            ("state", 10),
            ("state", 50),
            ("out-of-domain", 10),
            ("in-domain", 10),
            ("random", 10),
            ("no-augmentation", 10)
        ]
    );
    let state10 = &r.table[0];
    let train = state10.train.as_ref().unwrap();
    assert_eq!((train.successes, train.episodes), (17, 20));
    assert_eq!((train.jobs_done, train.jobs_total), (2, 2));
    let (lo, hi) = wilson(17, 20);
    assert_eq!((train.lo, train.hi), (lo, hi));
    let held = state10.held_out.as_ref().unwrap();
    assert_eq!((held.successes, held.episodes), (6, 20));
    let p = state10.paper.as_ref().unwrap();
    assert_eq!((p.train, p.held_out), (81.2, 14.1));
    let p50 = r.table[1].paper.as_ref().unwrap();
    assert_eq!((p50.train, p50.held_out), (83.3, 31.6));
    let p = r.table[2].paper.as_ref().unwrap();
    assert_eq!((p.train, p.held_out), (51.3, 9.5));
    let p = r.table[3].paper.as_ref().unwrap();
    assert_eq!((p.train, p.held_out), (88.7, 18.8));
    assert!(r.table[4].paper.is_none() && r.table[5].paper.is_none());
    let methods: Vec<Method> = r.table.iter().map(|x| x.method).collect();
    assert_eq!(
        methods,
        [
            Method::State,
            Method::State,
            Method::FrozenImageNet,
            Method::FrozenInDomain,
            Method::FrozenRandom,
            Method::NoAugmentation
        ]
    );
    assert_eq!(state10.final_val_loss, Some(0.02));
    assert!(r.missing.is_empty(), "{:?}", r.missing);

    // per task: open-microwave comes from shard 0 only: 8/10 train
    let t = r
        .per_task
        .iter()
        .find(|t| t.task == "open-microwave" && t.variant == "state" && t.train_layouts == 10)
        .unwrap();
    let c = t.train.as_ref().unwrap();
    assert_eq!(
        (c.successes, c.episodes, c.jobs_done, c.jobs_total),
        (8, 10, 1, 1)
    );
    assert_eq!(r.per_task.len(), 2 * 6);

    // experts: 0.85 is refused, 0.90, 0.95 and 1.0 pass
    assert_eq!(r.experts.all.total, 4);
    assert_eq!(r.experts.all.accepted, 3);
    assert_eq!(r.experts.tasks.len(), 2);
    assert_eq!(r.experts.tasks[0].accepted, 1);
    assert!(close(r.experts.tasks[0].median_success.unwrap(), 0.875));
    assert_eq!(r.experts.all.median_core_seconds, Some(11.5));

    // compute
    let collect = r.compute.iter().find(|s| s.stage == "collect").unwrap();
    assert_eq!((collect.jobs, collect.bytes), (4, 4000));
    assert!(close(collect.core_seconds, 46.0));
    assert!(close(collect.busy_seconds, 40.0));
    assert_eq!(r.campaign.wall_seconds, Some(600.0));

    // plot data
    assert_eq!(r.plot_data.expert_curves.len(), 4);
    assert_eq!(r.plot_data.expert_curves[0].len(), 3);
    assert_eq!(r.plot_data.bc.len(), 6);
    assert_eq!(r.plot_data.moco.len(), 1);
    assert_eq!(r.plot_data.episodes[0].variant, "state");
}

#[test]
fn median_curve_carries_stopped_experts() {
    let m = median_curve(&[
        vec![(0.0, 0.95)],
        vec![(0.0, 0.1), (5.0, 0.5), (10.0, 0.9)],
        vec![(0.0, 0.2), (5.0, 0.3)],
    ]);
    assert_eq!(m, vec![(0.0, 0.2), (5.0, 0.5), (10.0, 0.9)]);
}

fn decode_png(path: &Path) -> (u32, u32) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    (info.width, info.height)
}

#[test]
fn writes_md_csv_json_and_decodable_pngs() {
    let dir = tempfile::tempdir().unwrap();
    let mut r = build_report(synthetic(true));
    let md_path = write_files(&mut r, dir.path()).unwrap();
    assert_eq!(md_path, dir.path().join("report.md"));
    let md = std::fs::read_to_string(&md_path).unwrap();
    assert!(
        md.contains("| variant | method | train layouts | train success [95% CI] |"),
        "{md}"
    );
    // state at 10 layouts: 17/20 with the paper's 81.2 / 14.1 beside it
    let (lo, hi) = wilson(17, 20);
    let want = format!(
        "| state | state (paper) | 10 | 85.0% [{:.1}, {:.1}] | 20 | 81.2% | 30.0%",
        100.0 * lo,
        100.0 * hi
    );
    assert!(md.contains(&want), "{want}\n{md}");
    assert!(md.contains("| 14.1% |"));
    assert!(md.contains("| random | frozen random encoder (ablation) | 10 |"));
    assert!(md.contains("| no-augmentation | no augmentation (ablation) | 10 |"));
    // a policy with a calibrated DoF estimate gets its readings' table, the others no row in it
    assert!(
        md.contains(
            "| random | 10 | 0.10 | 0.20 | 0.30 | 0.40 | 0.50 | 0.83 | 0.85 | 0.59 | 0.84 |"
        ),
        "{md}"
    );
    assert!(md.contains(
        "| variant | train layouts | knob1 | knob2 | knob3 | knob4 | light | slide_door |"
    ));
    // a smoothed estimate shows its r^2 beside the raw one
    assert!(
        md.contains("| no-augmentation | 10 | 0.50 → 0.70 | 0.50 → 0.70 |"),
        "{md}"
    );
    assert_eq!(
        md.matches(" | 0.83 | 0.85 | 0.59 | 0.84 |").count(),
        1,
        "one policy has readings"
    );
    assert!(md.contains("| — |"), "the ablations have no paper figure");
    assert!(md.contains("open-microwave") && md.contains("## Compute per stage"));
    for p in [
        "success_10.png",
        "success_50.png",
        "expert_curves.png",
        "bc_loss.png",
        "moco_loss.png",
        "episodes.png",
    ] {
        assert!(r.plots.iter().any(|x| x == p), "{p} not in {:?}", r.plots);
        assert!(md.contains(&format!("]({p})")), "{p} not embedded");
        let (w, h) = decode_png(&dir.path().join(p));
        assert!(w >= 200 && h >= 100, "{p}: {w}x{h}");
    }
    assert_eq!(
        decode_png(&dir.path().join("expert_curves.png")),
        (720, 420)
    );
    let csv = std::fs::read_to_string(dir.path().join("report.csv")).unwrap();
    assert!(csv.starts_with("variant,train_layouts,task,split,successes,episodes"));
    assert!(csv.contains("state,10,all,train,17,20,0.850000,"));
    assert!(csv.contains(",0.8120\n"));
    let j: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("report.json")).unwrap())
            .unwrap();
    assert_eq!(j["table"].as_array().unwrap().len(), 6);
    assert_eq!(j["table"][0]["paper"]["held_out"], 14.1);
    assert_eq!(j["campaign"]["name"], "smoke");
    let term = table::terminal(&r);
    assert!(
        term.contains("no-augmentation") && term.contains("81.2%"),
        "{term}"
    );
}

#[test]
fn without_eval_the_report_says_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let mut r = build_report(synthetic(false));
    assert!(
        r.table
            .iter()
            .all(|x| x.train.is_none() && x.held_out.is_none())
    );
    assert_eq!(r.table.len(), 6, "the variants come from the train_bc jobs");
    assert!(
        r.missing.iter().any(|m| m.contains("`eval`")),
        "{:?}",
        r.missing
    );
    assert!(
        r.missing
            .iter()
            .any(|m| m.contains("no evaluation results"))
    );
    write_files(&mut r, dir.path()).unwrap();
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(md.contains("## Not there yet") && md.contains("## The expert filter"));
    assert!(r.plots.contains(&"expert_curves.png".to_string()));
    assert!(
        !r.plots
            .iter()
            .any(|p| p.starts_with("success_") || p == "episodes.png")
    );

    // a stage left out while later ones run (a state-only campaign without `compress`) is not reported missing
    let mut input = synthetic(true);
    input.jobs.retain(|j| j.stage != "compress");
    input.campaign.stages.retain(|s| s.name != "compress");
    let r = build_report(input);
    assert!(
        !r.missing.iter().any(|m| m.contains("`compress`")),
        "{:?}",
        r.missing
    );

    // an empty campaign (only experts being planned) still writes
    let mut input = synthetic(false);
    input.jobs.retain(|j| j.kind == "train_expert");
    input.campaign.stages.truncate(1);
    let mut r = build_report(input);
    assert!(
        r.missing
            .iter()
            .any(|m| m.contains("stage `eval` is not in this campaign"))
    );
    write_files(&mut r, dir.path()).unwrap();
}

#[test]
fn episode_artifact_parses() {
    use safetensors::tensor::{Dtype, TensorView};
    let frames = vec![9u8; 3 * 4 * 5 * 3];
    let view = TensorView::new(Dtype::U8, vec![3, 4, 5, 3], &frames).unwrap();
    let meta = HashMap::from([
        ("task".to_string(), "open-microwave".to_string()),
        ("layout_seed".to_string(), "77".to_string()),
        ("variant".to_string(), "in-domain".to_string()),
        ("split".to_string(), "held_out".to_string()),
        ("success".to_string(), "true".to_string()),
    ]);
    let plain = safetensors::serialize(vec![("frames", view)], Some(meta)).unwrap();
    let file = cacti_core::formats::compress(plain, 3).unwrap();
    let j = job(
        "e",
        "eval",
        "eval",
        json!({"variant": "in-domain", "train_layouts": 10, "split": "held_out"}),
        Value::Null,
    );
    let e = fetch::parse_episode(&j, &file).unwrap();
    assert_eq!((e.steps, e.height, e.width), (3, 4, 5));
    assert_eq!(
        (e.task.as_str(), e.layout_seed, e.success),
        ("open-microwave", 77, true)
    );
    assert_eq!(e.train_layouts, 10);
    assert_eq!(charts::strip_steps(100, 16).len(), 16);
    assert_eq!(charts::strip_steps(23, 16), vec![0, 5, 10, 15, 20, 22]);
}

/// A variant named like the paper's in-domain row whose method is state estimation from the cameras gets no paper
/// figure, and its row says what it is.
#[test]
fn a_paper_figure_stands_only_beside_the_papers_method() {
    let mut input = synthetic(true);
    for j in input.jobs.iter_mut().filter(|j| j.kind == "train_bc") {
        if j.params["variant"] == "in-domain" {
            j.params["input"] = json!("estimated-state");
            j.params["encoder"] =
                json!({"name": "moco", "arch": "small", "weights": {"kind": "trained"}});
        }
    }
    let r = build_report(input);
    let row = r.table.iter().find(|x| x.variant == "in-domain").unwrap();
    assert_eq!(row.method, Method::StateEstimation);
    assert!(row.paper.is_none());
    let md = table::markdown(&r);
    let line = md.lines().find(|l| l.starts_with("| in-domain |")).unwrap();
    assert!(line.contains("state estimation from cameras"), "{line}");
    assert!(!line.contains("88.7"), "{line}");
}

#[test]
fn each_encoders_probe_is_a_row_of_r2_across_and_within_episodes() {
    let mut input = synthetic(true);
    let mut across = vec![json!(0.9); 15];
    across[1] = Value::Null;
    input.jobs.push(job(
        "probe-moco",
        "probe",
        "probe",
        json!({"encoder": "moco", "augmented": true, "max_rows": 100, "test_every": 5}),
        json!({"encoder": "moco", "augmented": true, "r2_across": across, "r2_within": vec![0.25; 15],
               "mean_r2_across": 0.9, "mean_r2_within": 0.25}),
    ));
    let r = build_report(input);
    assert_eq!(r.probes.len(), 1);
    assert_eq!(r.probes[0].across[1], None);
    let md = table::markdown(&r);
    assert!(md.contains("## Encoder probes"), "{md}");
    assert!(
        md.contains("| moco | 0.90 / 0.25 | 0.90 / 0.25 | — / 0.25 |"),
        "{md}"
    );
}
