//! The Robot Benchmark Portal web application.
//!
//! Layout: [`config`] resolves settings; [`server`] opens the store and serves [`routes::router`];
//! [`routes`] is the route table (every route with its required role) and thin handlers;
//! [`context`] identifies the caller and enforces CSRF; [`accounts`] holds the account rules;
//! [`auth`] the primitives (passwords, secrets, rate limits).

pub mod accounts;
pub mod alerts;
pub mod app;
pub mod assets;
pub mod auth;
pub mod cells;
pub mod cli;
pub mod config;
pub mod context;
pub mod datasets;
pub mod docs;
pub mod episodes;
pub mod error;
pub mod evaluation;
pub mod extract;
pub mod instance;
pub mod metrics;
pub mod notify;
pub mod page_cache;
pub mod read_gate;
pub mod results;
pub mod robots;
pub mod routes;
pub mod secrets;
pub mod server;
pub mod signals;
pub mod spool;
pub mod starter_kit;
pub mod stops;
pub mod telemetry;
pub mod teleop;
pub mod views;
pub mod visibility;
pub mod workers;

pub use config::Config;
pub use server::{RunningServer, start};
