//! Evaluation metrics for `ivggt eval`.
