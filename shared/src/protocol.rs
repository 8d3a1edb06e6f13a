//! The messages between the coordinator and a `worker serve` process. Each message is one
//! JSON document in one iceoryx2 sample (see [`crate::ipc`]), externally tagged
//! (`{"finished": {...}}`): serde decodes that in one pass, where an internal tag would
//! first buffer the whole document (a result is ~56 kB); every job-related message
//! carries the job id and the attempt number, so that the coordinator can ignore reports
//! of an attempt it has already given up on.

use crate::run::{RunResult, RunSpec, RungReport, StopAt};
use serde::{Deserialize, Serialize};

/// Coordinator → worker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ToWorker {
    /// The answer to a matching [`ToCoordinator::Hello`].
    Welcome,
    /// The versions differ: the worker exits with this reason.
    Reject {
        reason: String,
    },
    Job(Box<JobOrder>),
    /// Stop the job now (timeout); the worker answers with `Error` for it.
    Cancel {
        job_id: String,
        attempt: u32,
    },
    /// Finish nothing more; exit.
    Shutdown,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobOrder {
    pub job_id: String,
    pub attempt: u32,
    pub spec: RunSpec,
    /// A pruned sweep's rung: the run stops there and reports [`ToCoordinator::Rung`]
    /// instead of training to its last step.
    #[serde(default)]
    pub stop_at: Option<StopAt>,
}

/// Worker → coordinator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ToCoordinator {
    Hello {
        protocol: u32,
        code_version: String,
        pid: u32,
    },
    /// Sent every second, busy or not; `job` is what the worker is doing.
    Heartbeat { job: Option<(String, u32)> },
    Started {
        job_id: String,
        attempt: u32,
        /// The checkpoint step the run continues from, if any.
        resumed_from: Option<usize>,
    },
    Progress {
        job_id: String,
        attempt: u32,
        step: usize,
        total: usize,
        loss: f64,
    },
    /// The run ended and produced a result (completed, failed or collapsed: all are data).
    Finished {
        job_id: String,
        attempt: u32,
        result: Box<RunResult>,
    },
    /// The run stopped at the rung its order named ([`JobOrder::stop_at`]), checkpointed
    /// there; the coordinator decides whether it goes on.
    Rung {
        job_id: String,
        attempt: u32,
        report: RungReport,
    },
    /// The run could not produce a result (bad data, I/O, cancelled); `reason` says why.
    Error {
        job_id: String,
        attempt: u32,
        reason: String,
    },
}

impl ToWorker {
    pub fn encode(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("protocol messages serialize")
    }
    pub fn decode(bytes: &[u8]) -> Result<ToWorker, serde_json::Error> {
        serde_json::from_slice(bytes)
    }
}

impl ToCoordinator {
    pub fn encode(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("protocol messages serialize")
    }
    pub fn decode(bytes: &[u8]) -> Result<ToCoordinator, serde_json::Error> {
        serde_json::from_slice(bytes)
    }
}
