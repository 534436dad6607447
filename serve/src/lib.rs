//! ogd-serve: the OpenAI chat-completions protocol, both ends.
//!
//! - [`wire`]: the request, response, stream-chunk and error bodies, as OpenAI, vLLM and SGLang send them;
//! - [`server`]: an axum server (`/v1/chat/completions`, `/v1/models`, `/health`) around a [`server::Generator`]
//!   that runs queued requests in batches on one thread (a model is not shared between threads);
//!   limits, API key, OpenAI-style JSON errors, server-sent events, and an optional fault mode;
//! - [`client`]: a reqwest client that retries 429s, 5xx, timeouts and malformed answers with backoff.
//!
//! Nothing here knows a model: `ogd serve` plugs InternVL in, `ogd reflect` talks to any server.

pub mod client;
mod error;
pub mod faults;
pub mod server;
pub mod wire;

pub use error::{ServeError, Result};
