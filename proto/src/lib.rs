//! The wire API between the coordinator, its workers and its CLI: generated from `proto/cacti.proto`, the client
//! channel (token, TLS) and, behind the `store` feature, the content-addressed artifact client. Nothing here knows
//! about scheduling; what the two planes say to each other inside a job's parameters is `cacti-core`'s vocabulary.

#[cfg(feature = "store")]
pub mod artifacts;

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("cacti.v1");
}

/// Encoded `FileDescriptorSet` of `cacti.proto`, served through gRPC reflection so `grpcurl` works.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/cacti_descriptor.bin"));

/// Metadata key that carries the bearer token on every RPC when the coordinator has one configured.
pub const AUTH_HEADER: &str = "authorization";

/// Largest message either side accepts (campaign texts, job listings); larger ones are refused with a clear status.
pub const MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;

pub mod client {
    //! A client channel to the coordinator that carries the bearer token, used by workers and the CLI alike.
    use std::time::Duration;
    use tonic::service::interceptor::InterceptedService;
    use tonic::transport::Channel;

    /// Adds `authorization: Bearer <token>` to every call.
    #[derive(Clone)]
    pub struct TokenInjector(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

    impl tonic::service::Interceptor for TokenInjector {
        fn call(
            &mut self,
            mut req: tonic::Request<()>,
        ) -> Result<tonic::Request<()>, tonic::Status> {
            if let Some(t) = &self.0 {
                req.metadata_mut().insert(super::AUTH_HEADER, t.clone());
            }
            Ok(req)
        }
    }

    pub type AuthChannel = InterceptedService<Channel, TokenInjector>;

    /// Why a channel could not be made.
    #[derive(Debug)]
    pub struct BadAddress(pub String);

    impl std::fmt::Display for BadAddress {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str(&self.0)
        }
    }

    impl std::error::Error for BadAddress {}

    /// How a client reaches a coordinator that serves TLS (`https://` URLs): the CA that signed the
    /// coordinator's certificate, and for mutual TLS this client's own certificate and key (PEM files).
    #[derive(Debug, Clone, Default)]
    pub struct ClientTls {
        pub ca: Option<std::path::PathBuf>,
        pub cert: Option<std::path::PathBuf>,
        pub key: Option<std::path::PathBuf>,
        /// The name to check the server's certificate against (default: the URL's host).
        pub domain: Option<String>,
    }

    impl ClientTls {
        fn is_set(&self) -> bool {
            self.ca.is_some() || self.cert.is_some() || self.key.is_some() || self.domain.is_some()
        }

        fn config(&self, url: &str) -> Result<tonic::transport::ClientTlsConfig, BadAddress> {
            use tonic::transport::{Certificate, ClientTlsConfig, Identity};
            let read = |flag: &str, p: &std::path::Path| {
                std::fs::read(p).map_err(|e| BadAddress(format!("{flag} {}: {e}", p.display())))
            };
            let Some(ca) = &self.ca else {
                return Err(BadAddress(format!(
                    "`{url}` is https: give --tls-ca FILE, the CA certificate (PEM) that signed the coordinator's"
                )));
            };
            let mut c =
                ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read("--tls-ca", ca)?));
            match (&self.cert, &self.key) {
                (Some(cert), Some(key)) => {
                    c = c.identity(Identity::from_pem(
                        read("--tls-cert", cert)?,
                        read("--tls-key", key)?,
                    ))
                }
                (None, None) => {}
                _ => {
                    return Err(BadAddress(
                        "mutual TLS needs both --tls-cert and --tls-key".into(),
                    ));
                }
            }
            if let Some(d) = &self.domain {
                c = c.domain_name(d.clone());
            }
            Ok(c)
        }
    }

    /// Selects rustls's aws-lc-rs provider for the process, once (two providers are linked in, so rustls cannot pick
    /// one by itself). Both TLS clients and the TLS server call it before building their configuration.
    pub fn install_crypto() {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            let _ = rustls::crypto::aws_lc_rs::default_provider().install_default();
        });
    }

    /// A lazily connecting channel; it reconnects by itself after failures.
    pub fn channel(url: &str, token: Option<&str>) -> Result<AuthChannel, BadAddress> {
        channel_tls(url, token, &ClientTls::default())
    }

    /// As [`channel`], with TLS settings for `https://` URLs.
    pub fn channel_tls(
        url: &str,
        token: Option<&str>,
        tls: &ClientTls,
    ) -> Result<AuthChannel, BadAddress> {
        let bad = |d: String| BadAddress(format!("invalid coordinator address `{url}`: {d}"));
        let mut endpoint = Channel::from_shared(url.to_string()).map_err(|e| bad(e.to_string()))?;
        if url.starts_with("https://") {
            install_crypto();
            endpoint = endpoint
                .tls_config(tls.config(url)?)
                .map_err(|e| bad(format!("TLS settings: {e}")))?;
        } else if tls.is_set() {
            return Err(bad(
                "TLS options were given but the URL is not https://".into()
            ));
        }
        let endpoint = endpoint
            .connect_timeout(Duration::from_secs(3))
            .tcp_nodelay(true)
            // a silent connection (a partition that drops packets) is noticed within ~10 s and replaced, so calls
            // waiting on it fail over instead of hanging until the kernel gives up
            .http2_keep_alive_interval(Duration::from_secs(5))
            .keep_alive_timeout(Duration::from_secs(5))
            .keep_alive_while_idle(true);
        let injector = match token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| bad("the token has characters a header cannot carry".into()))?,
            ),
            None => None,
        };
        Ok(InterceptedService::new(
            endpoint.connect_lazy(),
            TokenInjector(injector),
        ))
    }
}

pub mod common {
    //! Plumbing both binaries share: the access token, logging, and the shutdown signal.

    /// Reads the access token from `--token-file` or `CACTI_TOKEN`; an empty file or variable is an error.
    pub fn read_token(token_file: Option<&std::path::Path>) -> Result<Option<String>, String> {
        if let Some(p) = token_file {
            let t = std::fs::read_to_string(p)
                .map_err(|e| format!("--token-file {}: {e}", p.display()))?;
            let t = t.trim().to_string();
            if t.is_empty() {
                return Err(format!("--token-file {} is empty", p.display()));
            }
            return Ok(Some(t));
        }
        match std::env::var("CACTI_TOKEN") {
            Ok(t) if t.trim().is_empty() => Err("CACTI_TOKEN is set but empty".into()),
            Ok(t) => Ok(Some(t.trim().to_string())),
            Err(_) => Ok(None),
        }
    }

    /// How log lines are written: human-readable text, or one JSON object per line (for log shippers).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
    pub enum LogFormat {
        #[default]
        Text,
        Json,
    }

    impl std::str::FromStr for LogFormat {
        type Err = String;
        fn from_str(s: &str) -> Result<Self, String> {
            match s {
                "text" => Ok(LogFormat::Text),
                "json" => Ok(LogFormat::Json),
                other => Err(format!(
                    "unknown log format `{other}`: use `text` or `json`"
                )),
            }
        }
    }

    /// Installs the log subscriber (RUST_LOG, default info) writing to stderr. Colour only when stderr is a
    /// terminal, so files and pipes get plain text.
    pub fn init_logging(format: LogFormat) {
        init_logging_with(format, tracing_subscriber::layer::Identity::new());
    }

    /// As [`init_logging`], with one more layer that sees every event the filter lets through (the worker's job
    /// log capture).
    pub fn init_logging_with<L>(format: LogFormat, extra: L)
    where
        L: tracing_subscriber::Layer<tracing_subscriber::Registry> + Send + Sync + 'static,
    {
        use std::io::IsTerminal;
        use tracing_subscriber::prelude::*;
        let filter = tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
        let fmt = tracing_subscriber::fmt::layer()
            .with_writer(std::io::stderr)
            .with_target(false);
        let base = tracing_subscriber::registry().with(extra);
        let _ = match format {
            LogFormat::Text => base
                .with(fmt.with_ansi(std::io::stderr().is_terminal()))
                .with(filter)
                .try_init(),
            LogFormat::Json => base
                .with(fmt.json().with_current_span(false))
                .with(filter)
                .try_init(),
        };
    }

    /// Resolves when the process gets SIGTERM or SIGINT.
    pub async fn shutdown_signal() {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = match signal(SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => return std::future::pending().await,
        };
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
}
