//! Bad input end to end: malformed campaign files exit 2 with file:line:column and the key, and leave the database
//! unchanged; RPCs without the configured token are refused; `serve` refuses an open address without a token.

mod consistency;

use cacti_e2e::*;

const GOOD: &str =
    "[campaign]\nname = \"ok\"\n[[bench.stages]]\nname = \"a\"\ncount = 3\nwork = \"noop\"\n";

/// Stages 1-2 on which the stage 3-5 cases build.
const STAGES: &str = "[campaign]\nname = \"s\"\n[collect]\ntasks = [\"knob1_on\"]\ntrain_layouts = 1\nheldout_layouts = 1\n[augment]\nepisodes = 1\nepisodes_per_shard = 1\nresolution = 64\n";

async fn fingerprint(db: &std::path::Path) -> Vec<(String, i64)> {
    let pool = consistency::read_only(db).await;
    consistency::counts(
        &pool,
        &[
            "campaigns",
            "jobs",
            "job_state",
            "campaign_jobs",
            "deps",
            "attempts",
            "events",
        ],
    )
    .await
}

#[test]
fn malformed_campaigns_exit_2_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let _coord = serve(&db, port, &[], &[], &dir.path().join("coord.log"));
    wait_ready(port, &[]);
    let good = dir.path().join("good.toml");
    std::fs::write(&good, GOOD).unwrap();
    assert!(
        cli(port, &["submit", good.to_str().unwrap()], &[])
            .status
            .success()
    );
    let rt = tokio::runtime::Runtime::new().unwrap();
    let before = rt.block_on(fingerprint(&db));

    let cases: &[(&str, String, &str)] = &[
        (
            "syntax",
            "[campaign\nname = \"x\"\n".to_string(),
            "syntax.toml:1:",
        ),
        (
            "unknown-key",
            GOOD.replace("count = 3", "count = 3\ncolour = \"red\""),
            "syntax.toml",
        ),
        (
            "wrong-type",
            GOOD.replace("count = 3", "count = \"three\""),
            ":5:",
        ),
        (
            "zero-count",
            GOOD.replace("count = 3", "count = 0"),
            "bench.stages[0].count",
        ),
        (
            "missing-dep",
            format!("{GOOD}depends_on = [\"nope\"]\n"),
            "bench.stages[0].depends_on[0]",
        ),
        (
            "no-campaign",
            "[[bench.stages]]\nname = \"a\"\ncount = 1\n".to_string(),
            "campaign",
        ),
        (
            "bad-store",
            format!("{GOOD}[storage]\nartifacts = \"ftp://x\"\n"),
            "storage.artifacts",
        ),
        ("empty", String::new(), "campaign"),
        (
            "compress-arch",
            format!(
                "{STAGES}[[compress.encoders]]\nname = \"e\"\narch = \"vgg16\"\nweights = \"random\"\n"
            ),
            "compress.encoders[0].arch",
        ),
        (
            "compress-moco",
            format!(
                "{STAGES}[[compress.encoders]]\nname = \"e\"\narch = \"small\"\nweights = \"moco\"\n[compress.encoders.moco]\nmomentum = 1.5\n"
            ),
            "compress.encoders[0].moco.momentum",
        ),
        (
            "compress-state-targets",
            format!(
                "{STAGES}[[compress.encoders]]\nname = \"e\"\narch = \"small\"\nweights = \"moco\"\n[compress.encoders.moco]\nstate_targets = \"visible\"\n"
            ),
            "compress.encoders[0].moco.state_targets",
        ),
        (
            "train-proprio-encoder",
            format!(
                "{STAGES}[[compress.encoders]]\nname = \"e\"\narch = \"small\"\nweights = \"random\"\n[train]\n[[train.variants]]\nname = \"b\"\ninput = \"proprio\"\nencoder = \"e\"\n"
            ),
            "train.variants[0].encoder",
        ),
        (
            "train-encoder",
            format!(
                "{STAGES}[[compress.encoders]]\nname = \"e\"\narch = \"small\"\nweights = \"random\"\n[train]\n[[train.variants]]\nname = \"v\"\nencoder = \"nope\"\n"
            ),
            "train.variants[0].encoder",
        ),
        (
            "eval-pairs",
            format!(
                "{STAGES}[[compress.encoders]]\nname = \"e\"\narch = \"small\"\nweights = \"random\"\n[train]\n[[train.variants]]\nname = \"s\"\ninput = \"state\"\n[eval]\npairs_per_job = 0\n"
            ),
            "eval.pairs_per_job",
        ),
    ];
    for (name, text, expect) in cases {
        let path = dir.path().join(format!("{name}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = cli(port, &["submit", path.to_str().unwrap()], &[]);
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        let expect = expect.replace("syntax.toml", &format!("{name}.toml"));
        assert!(
            err.contains(&expect),
            "{name}: expected `{expect}` in: {err}"
        );
        assert!(
            err.contains(&format!("{name}.toml")),
            "{name}: file not named: {err}"
        );
    }
    // the unknown key is named with its line and column
    let out = cli(
        port,
        &[
            "submit",
            dir.path().join("unknown-key.toml").to_str().unwrap(),
        ],
        &[],
    );
    assert!(
        stderr(&out).contains("unknown-key.toml:6:1: key `colour`"),
        "{}",
        stderr(&out)
    );
    // not UTF-8
    let bin = dir.path().join("binary.toml");
    std::fs::write(&bin, [0xff, 0xfe, 0x00, 0x41]).unwrap();
    assert_eq!(
        cli(port, &["submit", bin.to_str().unwrap()], &[])
            .status
            .code(),
        Some(2)
    );
    // a missing file
    assert_eq!(
        cli(port, &["submit", "/nonexistent/x.toml"], &[])
            .status
            .code(),
        Some(2)
    );
    // `up` refuses before creating anything
    let data = dir.path().join("up-data");
    let out = cli(
        port,
        &[
            "up",
            dir.path().join("zero-count.toml").to_str().unwrap(),
            "--data-dir",
            data.to_str().unwrap(),
        ],
        &[],
    );
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(!data.exists(), "up created its data dir for a bad campaign");
    // unknown campaign id for a client command
    assert_eq!(
        cli(port, &["cancel", "no-such-campaign"], &[])
            .status
            .code(),
        Some(2)
    );

    let after = rt.block_on(fingerprint(&db));
    assert_eq!(before, after, "refused input changed the database");
}

#[test]
fn token_is_required_when_configured() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("cacti.db");
    let port = free_port();
    let secret = [("CACTI_TOKEN", "s3cret-token")];
    let _coord = serve(&db, port, &[], &secret, &dir.path().join("coord.log"));
    wait_ready(port, &secret);
    let out = cli(port, &["status"], &[]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("requires a token"),
        "{}",
        stderr(&out)
    );
    let out = cli(port, &["status"], &[("CACTI_TOKEN", "wrong")]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("invalid token"), "{}", stderr(&out));
    assert!(cli(port, &["workers"], &secret).status.success());
    // a token file works too
    let tf = dir.path().join("token");
    std::fs::write(&tf, "s3cret-token\n").unwrap();
    assert!(
        cli(port, &["--token-file", tf.to_str().unwrap(), "status"], &[])
            .status
            .success()
    );

    // an open address without a token is refused unless --insecure
    let port2 = free_port();
    let mut cmd = std::process::Command::new(coordinator_bin());
    let out = cmd
        .args(["serve", "--db"])
        .arg(dir.path().join("other.db"))
        .args(["--listen", &format!("0.0.0.0:{port2}")])
        .env_remove("CACTI_TOKEN")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("without a token"), "{}", stderr(&out));
}
