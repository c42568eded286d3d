//! The streaming server: ingest, latest-wins hand-off, render loop, deadline tracking,
//! the slice-distance controller and publish.
//!
//! Stages (see `shared/design/ARCHITECTURE.md`): [`ingest`] tasks decode volumes from TCP
//! connections into per-stream latest-wins slots ([`streams`]); one render thread
//! ([`render_loop`]) takes the newest volume of each stream, asks the stream's [`controller`]
//! for the settings, renders, and publishes the frame ([`publish`]); [`handle::ServerHandle`] is
//! the Rust API over all of it (statistics, scene changes, snapshots, frame subscription).

pub mod config;
pub mod controller;
pub mod params;
pub mod stats;
