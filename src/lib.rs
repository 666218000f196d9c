//! pacl: Predictive Action Chunk Learning.
//!
//! A declarative experiment framework: an experiment file declares a task, a data composition,
//! a critic variant, a conditioning strategy and N; the runner expands its sweep into runs and
//! executes each run's stages, sharing what runs have in common. See `docs/ARCHITECTURE.md`.

pub mod cli;
pub mod config;
pub mod dataset;
pub mod episode;
pub mod episode_file;
pub mod formats;
pub mod foxglove;
pub mod methods;
pub mod model;
pub mod pipeline;
pub mod report;
pub mod robot;
pub mod rollout;
pub mod runner;
pub mod sim;
pub mod stats;
