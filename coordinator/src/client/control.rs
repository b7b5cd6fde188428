//! What every client command shares: the control-service connection ([`Control`], plain or TLS) and the CLI's
//! failure with its exit code ([`CliError`]); and how a job's log line is printed. The commands (`cli`) and the
//! dashboard (`dash`) both use it; neither imports the other's internals.

use cacti_proto::v1 as pb;
use pb::control_service_client::ControlServiceClient;

pub type Control = ControlServiceClient<cacti_proto::client::AuthChannel>;

/// A CLI failure with the exit code it maps to.
#[derive(Debug)]
pub struct CliError {
    pub code: u8,
    pub message: String,
}

impl CliError {
    pub fn bad_input(m: impl Into<String>) -> Self {
        Self {
            code: 2,
            message: m.into(),
        }
    }
    pub fn failed(m: impl Into<String>) -> Self {
        Self {
            code: 1,
            message: m.into(),
        }
    }
}

impl From<tonic::Status> for CliError {
    fn from(s: tonic::Status) -> Self {
        let code = match s.code() {
            tonic::Code::InvalidArgument
            | tonic::Code::NotFound
            | tonic::Code::Unauthenticated
            | tonic::Code::OutOfRange => 2,
            _ => 1,
        };
        let hint = if s.code() == tonic::Code::Unavailable {
            " (is `coordinator serve` running there?)"
        } else {
            ""
        };
        CliError {
            code,
            message: format!("{}{hint}", s.message()),
        }
    }
}

pub fn connect(url: &str, token: Option<&str>) -> Result<Control, CliError> {
    connect_tls(url, token, &cacti_proto::client::ClientTls::default())
}

/// As [`connect`], with TLS settings for an `https://` coordinator.
pub fn connect_tls(
    url: &str,
    token: Option<&str>,
    tls: &cacti_proto::client::ClientTls,
) -> Result<Control, CliError> {
    let ch = cacti_proto::client::channel_tls(url, token, tls)
        .map_err(|e| CliError::bad_input(e.to_string()))?;
    Ok(ControlServiceClient::new(ch)
        .max_decoding_message_size(cacti_proto::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(cacti_proto::MAX_MESSAGE_BYTES))
}

/// Every job of a campaign (of one kind, or all kinds when `kind` is empty), `page` jobs per ListJobs call.
pub async fn list_all_jobs(
    c: &mut Control,
    campaign: &str,
    kind: &str,
    page: u32,
) -> Result<Vec<pb::JobInfo>, CliError> {
    let mut jobs = Vec::new();
    loop {
        let r = c
            .list_jobs(pb::ListJobsRequest {
                campaign_id: campaign.to_string(),
                kind: kind.to_string(),
                limit: page,
                offset: jobs.len() as u32,
                ..Default::default()
            })
            .await?
            .into_inner();
        let n = r.jobs.len();
        jobs.extend(r.jobs);
        if n == 0 || jobs.len() as u64 >= r.total {
            break;
        }
    }
    Ok(jobs)
}
