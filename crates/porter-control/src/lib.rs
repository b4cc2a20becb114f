//! porter-control: being written.
