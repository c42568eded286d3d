//! The demo's volume source: the simulator's streamer sending its beating heart to the server
//! over loopback (native format or OpenIGTLink) at a live-echo rate — the same path a real
//! acquisition takes. The simulator replays a precomputed cine loop (one heart cycle): it runs in
//! the server's own process, and generating every volume live would take CPU time from the
//! renderer that a real scanner's acquisition does not (on a 2-core machine, a whole core).

use std::net::SocketAddr;

use protocol::WireFormat;
use simulator::phantom::{PhantomKind, PhantomSpec};
use simulator::stream::{CineMode, StreamConfig, StreamReport, run_client};
use tokio_util::sync::CancellationToken;

/// Stream (device) name of the demo heart.
pub const DEMO_STREAM: &str = "heart";

/// Fastest demo rate (volumes/s): past a live echo's 20–30 by far, still a schedule the
/// simulator keeps.
pub const MAX_DEMO_RATE: f64 = 1000.0;
/// Smallest demo volume edge (voxels): the heart needs a few voxels across its wall.
pub const MIN_DEMO_SIZE: u32 = 8;
/// Largest demo volume edge (voxels): the simulator's largest phantom.
pub const MAX_DEMO_SIZE: u32 = simulator::phantom::MAX_DIM;

/// What the demo sends.
#[derive(Debug, Clone)]
pub struct DemoSource {
    /// Volumes per second.
    pub rate: f64,
    /// Edge length of the cubic volume.
    pub size: u32,
    /// OpenIGTLink instead of the native format.
    pub igtl: bool,
    /// Where the server listens.
    pub addr: SocketAddr,
}

impl DemoSource {
    /// The simulator configuration of the demo stream.
    pub fn stream_config(&self) -> StreamConfig {
        let format = if self.igtl {
            WireFormat::OpenIgtLink
        } else {
            WireFormat::Native
        };
        let mut c = StreamConfig::new(self.addr.to_string(), format, self.rate);
        let mut spec = PhantomSpec::new(PhantomKind::Heart, [self.size; 3]);
        spec.stream = DEMO_STREAM.to_owned();
        c.spec = spec;
        c.device = DEMO_STREAM.to_owned();
        c.cine = CineMode::Always;
        c
    }

    /// Streams until `stop`. Returns the simulator's report (what it sent).
    pub async fn run(self, stop: CancellationToken) -> Option<StreamReport> {
        let config = self.stream_config();
        match run_client(config, async move { stop.cancelled().await }).await {
            Ok(r) => Some(r),
            Err(e) => {
                tracing::error!(error = %e, "demo stream failed");
                None
            }
        }
    }
}
