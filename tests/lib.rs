//! End-to-end tests across crates. Each module is one concern:
//! - `pipeline`: world -> clip -> dataset file -> reader -> pose tokens, bytes and bounds checked.
//! - `explorer_http`: the explorer's pages and JSON API, called on the router without a socket.
//! - `explorer_protocol`: the websocket protocol on loopback: streaming, limits, malformed
//!   input, cancellation, disconnects, a full queue, panicking generators, shutdown.
//! - `explorer_browser`: the UI in headless Chromium (skipped, with a message, without
//!   /usr/bin/chromium; CI installs it): draw, generate, compare, export, permalink, screenshots.
//! - `support`: shared setup (in-process servers, a websocket client, a DevTools client).
