//! `eval`: the paper's Table IV, measured. Runs the real pipeline (frame-server with the
//! simulator, steer-proc, brake-proc, actuator, under the supervisor) for every condition and
//! steering model, reads the simulator's ground-truth summary and per-tick trace of each session,
//! and writes a Markdown table laid out like the paper's, a CSV and PNG plots.
//!
//! The library holds everything but the process orchestration, so it is unit tested:
//! [`plan`] (which sessions), [`results`] (reading a session's summaries), [`report`] (tables)
//! and [`plot`] (PNG charts).

pub mod plan;
pub mod plot;
pub mod report;
pub mod results;
