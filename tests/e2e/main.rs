//! End-to-end suite: every test starts a real `portal` server on 127.0.0.1:0 with its own
//! temporary data directory, against SQLite, or against PostgreSQL when
//! `PORTAL_TEST_DATABASE_URL` is set (each test then gets a fresh database on that server).
//! Browser tests drive a real headless Chromium through chromedriver when it is installed.

mod harness;

mod admin;
mod api;
mod auth;
mod bad_input;
mod browser;
mod canaries;
mod cell_classes;
mod cells;
mod cli;
mod datasets;
mod episodes;
mod faults;
mod fleet;
mod matrix;
mod multinode;
mod notifications;
mod ops;
mod policies;
mod provenance;
mod remote;
mod results;
mod robots;
mod scheduling;
mod starter_kit;
mod stops;
mod submissions;
mod teleop;
mod video;
