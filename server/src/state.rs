//! [`Shared`]: what the server's tasks share, each part owned by one stage.
//!
//! - [`Registry`]: the latest-wins slots and their accounting (ingest writes, the render thread
//!   takes);
//! - [`Scenes`]: what the operator asks of each stream (the handle writes, the render thread
//!   reads);
//! - [`Board`]: what the render thread rendered and decided (the render thread writes, the handle
//!   reads);
//! - [`Recorders`], [`Connections`]: ingest's side jobs and counters;
//! - [`Review`]: slice planes, cine rings and freeze (the render thread records, the handle
//!   reviews).
//! - [`MemoryBudget`]: the one bound over message bodies being received and volumes held.
//!
//! The controllers are not here: each belongs to the render thread (`render_loop.rs`).

use std::sync::{Arc, OnceLock};
use std::time::Instant;

use crate::audit::Audits;
use crate::board::Board;
use crate::budget::MemoryBudget;
use crate::config::ServerConfig;
use crate::frontier::Frontiers;
use crate::ingest::Recorders;
use crate::review::Review;
use crate::scene::Scenes;
use crate::stats::{Connections, ServerStatus, StreamStats, deadline_s};
use crate::streams::Registry;

/// Everything the server's tasks share.
#[derive(Debug)]
pub struct Shared {
    pub config: ServerConfig,
    /// The renderer in words, once the render thread has built it.
    pub backend: OnceLock<String>,
    /// The ingest address, once the listener is served.
    pub listen: OnceLock<String>,
    started: Instant,
    pub frontiers: Frontiers,
    pub registry: Registry,
    pub scenes: Scenes,
    pub board: Board,
    /// What the audit measured (the render thread writes, the handle reads).
    pub audits: Audits,
    pub recorders: Recorders,
    pub connections: Connections,
    /// Slice planes, cine rings, freeze (the render thread records, the handle reviews).
    pub review: Review,
    pub budget: Arc<MemoryBudget>,
    /// Where the budget's size came from, in words (`configured`, `auto: 50 % of …`).
    pub budget_source: String,
}

impl Shared {
    pub fn new(config: ServerConfig, frontiers: Frontiers) -> Self {
        let (budget, budget_source) = MemoryBudget::from_config(&config.memory);
        Shared {
            budget,
            budget_source,
            registry: Registry::new(&config),
            scenes: Scenes::new(config.default_scene.clone()),
            board: Board::new(config.controller.decisions_kept, config.stats_window),
            audits: Audits::new(&config.audit),
            recorders: Recorders::new(&config),
            connections: Connections::default(),
            review: Review::new(&config.review),
            frontiers,
            backend: OnceLock::new(),
            listen: OnceLock::new(),
            started: Instant::now(),
            config,
        }
    }

    /// One stream's statistics, assembled from the stages that own them.
    pub fn stream_stats(&self, stream: &str) -> Option<StreamStats> {
        let mut s = StreamStats {
            stream: stream.to_owned(),
            ..StreamStats::default()
        };
        if !self.registry.fill_stream(stream, &mut s) {
            return None;
        }
        s.scene = self.scenes.get(stream);
        s.deadline_s = deadline_s(s.inter_arrival_s, s.scene.latency_budget_s);
        self.board.fill(stream, &mut s);
        self.audits.fill(stream, &mut s);
        self.recorders.fill(stream, &mut s);
        Some(s)
    }

    /// Every stream's statistics, in stream-name order.
    pub fn all_stream_stats(&self) -> Vec<StreamStats> {
        self.registry
            .names()
            .iter()
            .filter_map(|n| self.stream_stats(n))
            .collect()
    }

    /// Seconds since the server started.
    pub fn uptime_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    pub fn status(&self) -> ServerStatus {
        let mut st = ServerStatus {
            version: env!("CARGO_PKG_VERSION").to_owned(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            listen: self.listen.get().cloned().unwrap_or_default(),
            backend: self.backend.get().cloned().unwrap_or_default(),
            frontier_source: self.frontiers.source.clone(),
            audit: self.audits.totals_now(),
            ..ServerStatus::default()
        };
        self.registry.fill_status(&mut st);
        self.connections.fill(&mut st);
        st.memory = self.budget.status();
        st
    }
}
