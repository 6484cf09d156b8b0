//! How long this worker waits for anything outside itself: the coordinator's answers, the
//! ring's pieces, the heartbeat's replies. Every wait has a deadline, so that a peer that
//! stops (crashed, hung, SIGSTOPped, cut off) ends the run with an error naming it instead
//! of leaving this worker waiting forever. Dead connections are also found sooner by HTTP/2
//! keepalive (`proto::transport`, 30 s); these are the bounds when the connection lives on.

use std::time::Duration;

use allreduce::RingOptions;
use clap::Args;

use crate::session;

/// The deadline flags.
#[derive(Debug, Args)]
#[command(next_help_heading = "Deadlines")]
pub struct Deadlines {
    /// Seconds the coordinator may take to answer a call it answers at once (heartbeat, step
    /// report, shutdown). They take milliseconds; 30 s spares a loaded coordinator, and a
    /// hung one still shows well within --heartbeat-patience.
    #[arg(long, env = "MONODIST_RPC_TIMEOUT", value_parser = positive(), default_value_t = 30, value_name = "SECS")]
    pub rpc_timeout: u64,
    /// Seconds a call that waits for the other workers, or carries weights, may take
    /// (register, ready, epoch end, blob uploads and downloads). Register waits for the last
    /// worker to join, which the coordinator allows --register-timeout (600 s by default);
    /// ready waits for every worker to build its networks, epoch end for the slowest one's
    /// last step and the checkpoint. 900 s outlasts them, so that the coordinator, which
    /// names the missing worker, gives up first; a coordinator that hangs is found within
    /// --heartbeat-patience instead.
    #[arg(long, env = "MONODIST_WAIT_TIMEOUT", value_parser = positive(), default_value_t = 900, value_name = "SECS")]
    pub wait_timeout: u64,
    /// Seconds the ring may wait for the previous rank's next piece. A rank waits there for
    /// the slowest rank's whole step: a GPU's first step with a cold --kernel-cache autotunes
    /// for minutes (over 200 s on an H100, with no end measured), hence 900 s. A peer that
    /// died is found sooner, by keepalive; this catches one that lives but hangs.
    #[arg(long, env = "MONODIST_RING_TIMEOUT", value_parser = positive(), default_value_t = 900, value_name = "SECS")]
    pub ring_timeout: u64,
    /// Seconds without an answer to the heartbeat after which this worker gives up on the
    /// coordinator and exits, interrupting whatever it waits on. 60 s, as the coordinator's
    /// --heartbeat-timeout for a silent worker: either side of a run gives up on the other
    /// after the same minute.
    #[arg(
        long,
        env = "MONODIST_HEARTBEAT_PATIENCE",
        value_parser = positive(),
        default_value_t = 60,
        value_name = "SECS"
    )]
    pub heartbeat_patience: u64,
}

impl Deadlines {
    /// The deadlines of calls to the coordinator.
    pub fn calls(&self) -> session::Deadlines {
        session::Deadlines {
            short: seconds(self.rpc_timeout),
            wait: seconds(self.wait_timeout),
        }
    }

    /// The ring's options, with --ring-timeout as its read deadline.
    pub fn ring(&self) -> RingOptions {
        RingOptions {
            read_timeout: seconds(self.ring_timeout),
            ..RingOptions::default()
        }
    }

    pub fn heartbeat_patience(&self) -> Duration {
        seconds(self.heartbeat_patience)
    }
}

/// Whole seconds from 1: a deadline of 0 would fail every call.
fn positive() -> clap::builder::RangedU64ValueParser {
    clap::value_parser!(u64).range(1..)
}

fn seconds(value: u64) -> Duration {
    Duration::from_secs(value)
}
