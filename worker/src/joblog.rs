//! The job log capture: a tracing layer that adds the warnings and errors logged on a job's own thread to that
//! job's log ([`JobLog`]), which travels to the coordinator with the heartbeats and the final report. The job
//! thread says which job it runs with [`enter`]; progress messages join the log through `JobCtx::report`.

use crate::jobs::JobLog;
use std::cell::RefCell;
use std::fmt::Write as _;
use std::sync::{Arc, Mutex};
use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::layer::Context;

thread_local! {
    static CURRENT: RefCell<Option<Arc<Mutex<JobLog>>>> = const { RefCell::new(None) };
}

/// While the guard lives, warnings and errors of this thread go to `log` as well.
pub struct Entered(Option<Arc<Mutex<JobLog>>>);

pub fn enter(log: Arc<Mutex<JobLog>>) -> Entered {
    Entered(CURRENT.with(|c| c.replace(Some(log))))
}

impl Drop for Entered {
    fn drop(&mut self) {
        let prev = self.0.take();
        CURRENT.with(|c| *c.borrow_mut() = prev);
    }
}

/// The layer: warn and error events on a thread inside [`enter`], as `message key=value ...`.
pub struct JobLogLayer;

struct Fields(String);

impl Visit for Fields {
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.insert_str(0, value);
        } else {
            let _ = write!(self.0, " {}={value}", field.name());
        }
    }
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0.insert_str(0, &format!("{value:?}"));
        } else {
            let _ = write!(self.0, " {}={value:?}", field.name());
        }
    }
}

impl<S: Subscriber> tracing_subscriber::Layer<S> for JobLogLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let level = match *event.metadata().level() {
            Level::ERROR => "error",
            Level::WARN => "warn",
            _ => return,
        };
        CURRENT.with(|c| {
            if let Some(log) = c.borrow().as_ref() {
                let mut f = Fields(String::new());
                event.record(&mut f);
                log.lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(level, f.0);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::prelude::*;

    #[test]
    fn warnings_on_a_job_thread_join_its_log_and_nothing_else_does() {
        let subscriber = tracing_subscriber::registry().with(JobLogLayer);
        tracing::subscriber::with_default(subscriber, || {
            let log = Arc::new(Mutex::new(JobLog::default()));
            tracing::warn!("before the job");
            {
                let _g = enter(log.clone());
                tracing::info!("progress is not a warning");
                tracing::warn!(shard = 3, "bad frame");
                tracing::error!("it broke");
            }
            tracing::warn!("after the job");
            let lines = log.lock().unwrap().take(100, true);
            let got: Vec<(&str, &str)> = lines
                .iter()
                .map(|l| (l.level, l.message.as_str()))
                .collect();
            assert_eq!(
                got,
                vec![("warn", "bad frame shard=3"), ("error", "it broke")]
            );
        });
    }
}
