//! TLS and mutual TLS between the coordinator, the CLI and a worker, with certificates made in the test (rcgen):
//! handshakes accepted and refused as configured, and refusals that say what is wrong.

use cacti_e2e::*;
use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// A CA, and leaf certificates it signs, written as PEM files.
struct Ca {
    issuer: Issuer<'static, KeyPair>,
    pem: PathBuf,
}

fn ca(dir: &Path, name: &str) -> Ca {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name
        .push(DnType::CommonName, format!("{name} CA"));
    p.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let key = KeyPair::generate().unwrap();
    let cert = p.self_signed(&key).unwrap();
    let pem = dir.join(format!("{name}-ca.pem"));
    std::fs::write(&pem, cert.pem()).unwrap();
    Ca {
        issuer: Issuer::new(p, key),
        pem,
    }
}

/// A leaf certificate for `names` signed by `ca`: (cert.pem, key.pem).
fn leaf(dir: &Path, ca: &Ca, file: &str, names: &[&str]) -> (PathBuf, PathBuf) {
    let mut p =
        CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
    p.distinguished_name.push(DnType::CommonName, file);
    p.use_authority_key_identifier_extension = true;
    let key = KeyPair::generate().unwrap();
    let cert = p.signed_by(&key, &ca.issuer).unwrap();
    let (c, k) = (
        dir.join(format!("{file}.pem")),
        dir.join(format!("{file}-key.pem")),
    );
    std::fs::write(&c, cert.pem()).unwrap();
    std::fs::write(&k, key.serialize_pem()).unwrap();
    (c, k)
}

fn client(url: &str, tls: &[&str], args: &[&str]) -> std::process::Output {
    Command::new(coordinator_bin())
        .arg("--coordinator")
        .arg(url)
        .args(tls)
        .args(args)
        .env_remove("CACTI_TOKEN")
        .output()
        .unwrap()
}

fn p(x: &Path) -> &str {
    x.to_str().unwrap()
}

#[test]
fn tls_and_mutual_tls_accept_and_refuse_as_configured() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = ca(d, "good");
    let rogue = ca(d, "rogue");
    let (srv_cert, srv_key) = leaf(d, &good, "server", &["localhost", "127.0.0.1"]);
    let (cli_cert, cli_key) = leaf(d, &good, "client", &["client"]);
    let (bad_cert, bad_key) = leaf(d, &rogue, "intruder", &["client"]);

    // 1. server TLS: a client that trusts the CA gets in; one without --tls-ca, with the wrong CA, or on
    //    plain http does not
    let port = free_port();
    let url = format!("https://localhost:{port}");
    let _coord = serve(
        &d.join("tls.db"),
        port,
        &["--tls-cert", p(&srv_cert), "--tls-key", p(&srv_key)],
        &[],
        &d.join("tls.log"),
    );
    let ok_args = ["--tls-ca", p(&good.pem)];
    let end = std::time::Instant::now() + Duration::from_secs(20);
    while !client(&url, &ok_args, &["status", "--json"])
        .status
        .success()
    {
        assert!(
            std::time::Instant::now() < end,
            "TLS coordinator never answered"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let no_ca = client(&url, &[], &["status"]);
    assert_eq!(no_ca.status.code(), Some(2));
    assert!(stderr(&no_ca).contains("--tls-ca"), "{}", stderr(&no_ca));
    let wrong_ca = client(&url, &["--tls-ca", p(&rogue.pem)], &["status"]);
    assert!(!wrong_ca.status.success());
    let plain = client(&format!("http://127.0.0.1:{port}"), &[], &["status"]);
    assert!(
        !plain.status.success(),
        "plain http reached a TLS coordinator"
    );
    let http_with_tls = client(&format!("http://127.0.0.1:{port}"), &ok_args, &["status"]);
    assert_eq!(http_with_tls.status.code(), Some(2));
    assert!(
        stderr(&http_with_tls).contains("not https://"),
        "{}",
        stderr(&http_with_tls)
    );
    println!(
        "tls: trusted CA accepted; refused: no --tls-ca ({}), wrong CA ({}), plain http",
        stderr(&no_ca).trim(),
        stderr(&wrong_ca).trim()
    );

    // 2. mutual TLS: only clients with a certificate from the client CA get in; a worker runs a campaign
    let mport = free_port();
    let murl = format!("https://localhost:{mport}");
    let _mcoord = serve(
        &d.join("mtls.db"),
        mport,
        &[
            "--tls-cert",
            p(&srv_cert),
            "--tls-key",
            p(&srv_key),
            "--tls-client-ca",
            p(&good.pem),
        ],
        &[],
        &d.join("mtls.log"),
    );
    let mine = [
        "--tls-ca",
        p(&good.pem),
        "--tls-cert",
        p(&cli_cert),
        "--tls-key",
        p(&cli_key),
    ];
    let end = std::time::Instant::now() + Duration::from_secs(20);
    while !client(&murl, &mine, &["status", "--json"]).status.success() {
        assert!(
            std::time::Instant::now() < end,
            "mTLS coordinator never answered"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let anonymous = client(&murl, &ok_args, &["status"]);
    assert!(
        !anonymous.status.success(),
        "a client without a certificate got in"
    );
    let intruder = client(
        &murl,
        &[
            "--tls-ca",
            p(&good.pem),
            "--tls-cert",
            p(&bad_cert),
            "--tls-key",
            p(&bad_key),
        ],
        &["status"],
    );
    assert!(
        !intruder.status.success(),
        "a certificate from another CA got in"
    );
    let half = client(
        &murl,
        &["--tls-ca", p(&good.pem), "--tls-cert", p(&cli_cert)],
        &["status"],
    );
    assert_eq!(half.status.code(), Some(2));
    assert!(stderr(&half).contains("--tls-key"), "{}", stderr(&half));

    let spec = d.join("c.toml");
    std::fs::write(
        &spec,
        "[campaign]\nname = \"tls\"\n[[bench.stages]]\nname = \"a\"\ncount = 20\nwork = \"noop\"\nartifact_bytes = 64\n",
    )
    .unwrap();
    let sub = client(&murl, &mine, &["submit", p(&spec)]);
    assert!(sub.status.success(), "{}", stderr(&sub));
    let id = stdout(&sub).trim().to_string();
    let mut w = Command::new(worker_bin());
    w.args([
        "--coordinator",
        &murl,
        "--slots",
        "2",
        "--name",
        "tls-worker",
    ])
    .args(&mine)
    .arg("--cache-dir")
    .arg(d.join("cache"))
    .env_remove("CACTI_TOKEN")
    .stdout(std::process::Stdio::null())
    .stderr(std::fs::File::create(d.join("worker.log")).unwrap());
    let _w = Proc::spawn(&mut w);
    let end = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let out = client(&murl, &mine, &["status", &id, "--json"]);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        if v["campaigns"][0]["state"] == "succeeded" {
            break;
        }
        assert!(
            std::time::Instant::now() < end,
            "campaign over mutual TLS did not finish: {v}\n{}",
            std::fs::read_to_string(d.join("worker.log")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    println!(
        "mutual tls: client certificate accepted, worker ran 20 jobs; refused: no certificate, a rogue CA's certificate, a certificate without its key"
    );
}
