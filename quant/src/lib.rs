//! Model files: reading upstream checkpoints and writing ours.
