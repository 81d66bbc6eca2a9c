//! # zima-train — datasets, statistics and (later) the training loops
//!
//! - [`data`]: episodes from MCAP / ROS 2 recordings ([`data::load_episodes`]), the MCAP
//!   writer used by the recorder and dataset converters ([`data::EpisodeWriter`]), video-only
//!   sources ([`data::VideoOnlySource`]), the normaliser fit behind `zima stats`
//!   ([`data::fit_normalizer`]) and `zima dataset inspect` ([`data::inspect_report`]).
#![warn(missing_docs)]

pub mod data;
pub mod parallel;
pub mod run;
pub mod train;

pub use data::DataError;
