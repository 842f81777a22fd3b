//! Workloads of the `grasp-bench` command, shared with the tests that run them in bounded form.

pub mod clear;
pub mod naive;
pub mod planning;
