//! The streaming server: ingest, latest-wins hand-off, render loop, deadline tracking,
//! the slice-distance controller and publish.
//!
//! Stages (see `shared/design/ARCHITECTURE.md`): [`ingest`] tasks decode volumes from TCP
//! connections into per-stream latest-wins slots ([`streams`]); one render thread
//! ([`render_loop`]) takes the newest volume of each stream, asks the stream's [`controller`]
//! for the settings, renders, and publishes the frame ([`publish`]); [`handle::ServerHandle`] is
//! the Rust API over all of it (statistics, scene changes, snapshots, frame subscription).

pub mod backend;
pub mod config;
pub mod connect;
pub mod controller;
pub mod demo;
pub mod handle;
pub mod http;
pub mod ingest;
pub mod params;
pub mod publish;
pub mod record;
pub mod render;
pub mod render_loop;
pub mod server;
pub mod stats;
pub mod streams;

pub use config::ServerConfig;
pub use handle::ServerHandle;
pub use server::{Server, ServerError, run};
