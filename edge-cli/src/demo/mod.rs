//! `ivggt demo`: no files needed. A small deterministic (untrained) model and a synthetic room.
pub mod scene;
