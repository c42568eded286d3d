//! What the benches share: their environment knobs, the phantom's phases generated up front,
//! and a real server on a loopback port.

use std::net::SocketAddr;

use protocol::Volume;
use server::{Server, ServerConfig, ServerError, ServerHandle};
use simulator::phantom::{Generator, PhantomSpec};
use tokio::net::TcpListener;
use tokio::task::JoinHandle;

/// Distinct phases of the phantom's heartbeat, generated up front and cycled through.
pub const PHASES: u32 = 6;

/// The environment variable `name` parsed, else `default`.
pub fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// [`PHASES`] volumes of `spec`'s phantom, evenly over one heartbeat.
pub fn phases(spec: &PhantomSpec) -> Vec<Volume> {
    let g = Generator::new(spec, 7);
    let period = spec.heart.period_s();
    (0..PHASES)
        .map(|i| g.generate(period * f64::from(i) / f64::from(PHASES)))
        .collect()
}

/// A real server with `cfg` serving a loopback port until it is shut down: its handle, its
/// address and its task.
pub async fn serve(
    cfg: ServerConfig,
) -> (
    ServerHandle,
    SocketAddr,
    JoinHandle<Result<(), ServerError>>,
) {
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = listener.local_addr().expect("addr");
    let server = tokio::task::spawn_blocking(move || Server::start(cfg))
        .await
        .expect("join")
        .expect("server start");
    let h = server.handle();
    let task =
        tokio::spawn(async move { server.run(listener, std::future::pending::<()>()).await });
    (h, addr, task)
}
