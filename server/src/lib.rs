//! The streaming server: ingest, latest-wins hand-off, render thread with the slice-distance
//! controller, publish.
//!
//! The flow (see `shared/design/ARCHITECTURE.md`): [`ingest`] tasks decode volumes from TCP
//! connections into per-stream latest-wins slots ([`streams`]); one render thread
//! ([`render_loop`]) takes the volume that has waited longest, has the stream's [`controller`]
//! decide the settings from the [`frontier`] and the [`cost_model`], renders it, tells the
//! controller what the frame took, and publishes the frame ([`publish`], [`board`]).
//! [`handle::ServerHandle`] is the Rust API over all of it (statistics, scene changes,
//! snapshots, frame subscription); [`state::Shared`] is what the stages share.

/// `field = flag` when the command-line flag was given (`Some`): a flag over the config file's
/// value. `flag` is cloned, so a borrowed flag struct is enough.
#[macro_export]
macro_rules! set_given {
    ($field:expr, $flag:expr) => {
        if let Some(v) = $flag.clone() {
            $field = v;
        }
    };
}

pub mod access;
pub mod audit;
pub mod backend;
pub mod board;
pub mod budget;
pub mod calibration;
pub mod config;
pub mod connect;
pub mod controller;
pub mod cost_model;
pub mod demo;
pub mod frontier;
pub mod handle;
pub mod http;
pub mod ingest;
pub mod publish;
pub mod record;
pub mod render;
pub mod render_loop;
pub mod review;
pub mod scene;
pub mod server;
pub mod state;
pub mod stats;
pub mod streams;

pub use config::ServerConfig;
pub use handle::ServerHandle;
pub use server::{Server, ServerError, run};
