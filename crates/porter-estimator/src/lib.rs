//! porter-estimator: being written.
