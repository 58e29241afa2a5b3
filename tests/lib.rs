//! End-to-end tests across crates. Each module is one concern:
//! - `pipeline`: world -> clip -> dataset file -> reader -> pose tokens, bytes and bounds checked.
//! - `explorer_http`: the explorer's pages and JSON API, called on the router without a socket.
//! - `explorer_protocol`: the websocket protocol on loopback: streaming, limits, malformed
//!   input, cancellation, disconnects, a full queue, panicking generators, shutdown.
//! - `explorer_browser`: the UI in headless Chromium (skipped, with a message, without
//!   /usr/bin/chromium; CI installs it): draw, generate, compare, export, permalink, screenshots.
//!   With the tiny random model: streaming rollouts, path following, drive-itself, attention overlays.
//! - `explorer_load`: N concurrent websocket clients (a benchmark run by hand, not a timing test).
//! - `study_http`: user-study admin auth (401), CSRF, escaping, blinding, idempotent votes, exports.
//! - `study_crash`: the real binary SIGKILLed while participants vote; every acknowledged vote survives.
//! - `study_browser`: a study created, taken (desktop and phone width) and analysed in Chromium.
//! - `support`, `study_support`: shared setup (in-process servers, a websocket client, a DevTools client).
