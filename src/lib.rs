//! Test and benchmark support for the workspace's top-level `tests/` and `benches/`: where the
//! golden vectors live and how outputs are compared with them.
