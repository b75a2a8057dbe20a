//! End-to-end tests of the synthetic sequence generator.
