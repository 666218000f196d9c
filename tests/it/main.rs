//! The integration-test binary: one module per area.

mod episode_file;
mod sim;
