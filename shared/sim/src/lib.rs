//! SKELETON: the synthetic world is being written.
