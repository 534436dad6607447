//! A chat-completions client that survives a busy or flaky server: 429s, 5xx, timeouts, dropped
//! connections and malformed answers are retried with exponential backoff (the server's
//! `Retry-After` when it sends one); other 4xx are final (retrying a bad request cannot help).

use std::time::Duration;

use crate::wire::{ChatCompletion, ChatRequest, ErrorBody};
use crate::{Result, ServeError};

#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// The API base, e.g. `http://127.0.0.1:8000/v1` (`/chat/completions` is appended).
    pub base_url: String,
    pub api_key: Option<String>,
    /// Per attempt.
    pub timeout: Duration,
    /// Attempts in all (1 = no retry).
    pub attempts: u32,
    pub backoff: Duration,
    pub max_backoff: Duration,
}

pub struct Client {
    http: reqwest::Client,
    url: String,
    opts: ClientOptions,
}

/// A completion and how many attempts it took.
#[derive(Debug, Clone)]
pub struct Answer {
    pub completion: ChatCompletion,
    pub text: String,
    pub attempts: u32,
}

enum Attempt {
    Final(ServeError),
    Retry { why: String, after: Option<Duration> },
}

impl Client {
    pub fn new(opts: ClientOptions) -> Result<Client> {
        if opts.base_url.starts_with("https://") {
            return Err(ServeError::Config(format!("{}: this build speaks plain HTTP only (serve behind a local port, or put a TLS-terminating proxy in front)", opts.base_url)));
        }
        let http = reqwest::Client::builder().timeout(opts.timeout).build().map_err(|e| ServeError::Config(format!("building the HTTP client: {e}")))?;
        let url = format!("{}/chat/completions", opts.base_url.trim_end_matches('/'));
        Ok(Client { http, url, opts })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// The ids of the models the server lists (`GET /models`), asked once.
    pub async fn models(&self) -> Result<Vec<String>> {
        let url = format!("{}/models", self.opts.base_url.trim_end_matches('/'));
        let mut r = self.http.get(&url);
        if let Some(k) = &self.opts.api_key {
            r = r.bearer_auth(k);
        }
        let fail = |message: String| ServeError::GaveUp { url: url.clone(), attempts: 1, last: message };
        let resp = r.send().await.map_err(|e| fail(e.to_string()))?;
        let status = resp.status();
        let body = resp.bytes().await.map_err(|e| fail(e.to_string()))?;
        if !status.is_success() {
            return Err(ServeError::Refused { url, status: status.as_u16(), message: String::from_utf8_lossy(&body).chars().take(200).collect() });
        }
        let list: crate::wire::ModelList = serde_json::from_slice(&body).map_err(|e| fail(format!("not a model list: {e}")))?;
        Ok(list.data.into_iter().map(|m| m.id).collect())
    }

    /// The completion of `req` (non-streaming), retried as the module says.
    pub async fn chat(&self, req: &ChatRequest) -> Result<Answer> {
        let mut last = String::new();
        for attempt in 1..=self.opts.attempts.max(1) {
            match self.once(req).await {
                Ok((completion, text)) => return Ok(Answer { completion, text, attempts: attempt }),
                Err(Attempt::Final(e)) => return Err(e),
                Err(Attempt::Retry { why, after }) => {
                    tracing::debug!(attempt, "retrying {}: {why}", self.url);
                    last = why;
                    if attempt < self.opts.attempts {
                        let exp = self.opts.backoff.saturating_mul(1 << (attempt - 1).min(16)).min(self.opts.max_backoff);
                        tokio::time::sleep(after.unwrap_or_default().max(exp)).await;
                    }
                }
            }
        }
        Err(ServeError::GaveUp { url: self.url.clone(), attempts: self.opts.attempts.max(1), last })
    }

    async fn once(&self, req: &ChatRequest) -> std::result::Result<(ChatCompletion, String), Attempt> {
        let mut r = self.http.post(&self.url).json(req);
        if let Some(k) = &self.opts.api_key {
            r = r.bearer_auth(k);
        }
        let resp = r.send().await.map_err(|e| Attempt::Retry { why: if e.is_timeout() { format!("no answer within {:?}", self.opts.timeout) } else { format!("request failed: {e}") }, after: None })?;
        let status = resp.status();
        let after = resp.headers().get(reqwest::header::RETRY_AFTER).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok()).map(Duration::from_secs);
        let body = resp.bytes().await.map_err(|e| Attempt::Retry { why: if e.is_timeout() { format!("no answer within {:?}", self.opts.timeout) } else { format!("reading the answer: {e}") }, after: None })?;
        if !status.is_success() {
            let message = serde_json::from_slice::<ErrorBody>(&body).map(|b| b.error.message).unwrap_or_else(|_| String::from_utf8_lossy(&body).chars().take(200).collect());
            if status.as_u16() == 429 || status.is_server_error() || status.as_u16() == 408 {
                return Err(Attempt::Retry { why: format!("{status}: {message}"), after });
            }
            return Err(Attempt::Final(ServeError::Refused { url: self.url.clone(), status: status.as_u16(), message }));
        }
        let completion: ChatCompletion = serde_json::from_slice(&body).map_err(|e| Attempt::Retry { why: format!("malformed answer ({e})"), after: None })?;
        let text = completion.choices.first().and_then(|c| c.message.content.clone()).ok_or_else(|| Attempt::Retry { why: "malformed answer (no choice with content)".into(), after: None })?;
        Ok((completion, text))
    }
}
