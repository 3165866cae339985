//! Benchmarks, apart from the serving rooms: the engine benchmark (`imle-vla bench`), the server
//! suite (`bench-serve`) and its load generator (also `soak`), a fixed-cost model to measure the
//! server alone, our vision tower against candle-transformers' (`bench-vision`), and the one
//! percentile rule they all report with.

mod dtype_pair;
pub mod engine;
pub mod fixed_cost;
pub mod loadgen;
pub mod replay;
pub mod serve;
pub mod stats;
pub mod vision;

pub use engine::{run, BenchOptions};
