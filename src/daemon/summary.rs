//! What a run of the daemon reports: its live progress and, when it stops, what it did.

use crate::estimators::grnn::online::OnlineGrnn;
use crate::pipeline::PipelineCounters;
use std::collections::BTreeMap;

/// Live progress, for the demo's progress bar and for tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub exposures_out: u64,
    pub samples_learned: u64,
}

/// What a run did, returned when it stops.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub pipeline: PipelineCounters,
    pub exposures_out: u64,
    pub bad_frames: BTreeMap<&'static str, u64>,
    pub references_received: u64,
    /// Reference datagrams that were not usable references, by reason (`undecodable`,
    /// `not_reference`, `flagged_invalid`, `bad_quaternion`, `time_mismatch`, `expired`).
    pub references_rejected: BTreeMap<&'static str, u64>,
    pub unmatched_exposures: u64,
    pub inline_dropped: u64,
    pub udp_send_errors: u64,
    /// Exposures whose CCSDS packets could not be encoded (sent nowhere over UDP).
    pub encode_failures: u64,
    /// Non-exposure messages from the tracker (relayed inline on a UART link).
    pub messages_in: u64,
    /// Host commands written to the tracker / dropped (link down, or no UART tracker).
    pub commands_to_tracker: u64,
    pub commands_dropped: u64,
    /// Why the input stopped, when it failed (a replay that could not be read): the run is a
    /// failure.
    pub input_error: Option<String>,
    pub checkpoints_written: u64,
    pub checkpoint_failures: u64,
    /// Why the checkpoint on the way out failed, if it did (the learned state since the last
    /// good checkpoint is lost: the caller exits non-zero).
    pub final_checkpoint_error: Option<String>,
    pub model: OnlineGrnn,
}
