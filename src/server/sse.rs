//! Server-Sent Events from an engine job: each text delta becomes one event, the end one or more.
//! The stream owns the [`JobHandle`], so a client that disconnects drops it and cancels the job.

use std::collections::VecDeque;
use std::convert::Infallible;
use std::time::Duration;

use axum::response::sse::{Event, KeepAlive, Sse};
use futures::stream::{self, Stream};

use crate::engine::{Completion, EngineError, Event as JobEvent, JobHandle};

/// How one route writes its events.
pub trait EventWriter: Send + 'static {
    fn token(&mut self, text: String) -> Event;
    /// The events that close the stream.
    fn done(&mut self, result: Result<Completion, EngineError>) -> Vec<Event>;
}

/// An SSE response over `job`, starting with `first` events (e.g. OpenAI's role chunk).
pub fn respond<W: EventWriter>(
    job: JobHandle,
    writer: W,
    first: Vec<Event>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let pending: VecDeque<Event> = first.into();
    let events = stream::unfold(
        (Some(job), pending, writer),
        |(mut job, mut pending, mut writer)| async move {
            loop {
                if let Some(event) = pending.pop_front() {
                    return Some((Ok(event), (job, pending, writer)));
                }
                let handle = job.as_mut()?;
                match handle.next().await {
                    Some(JobEvent::Token(text)) => pending.push_back(writer.token(text)),
                    Some(JobEvent::Started) => {}
                    Some(JobEvent::Done(result)) => {
                        pending.extend(writer.done(*result));
                        job = None;
                    }
                    // Session steps never come through this route.
                    Some(JobEvent::StepDone(_)) | None => job = None,
                }
            }
        },
    );
    // Comments every few seconds keep proxies from timing out during a long prefill, and make a write
    // fail (so the job is cancelled) soon after a client vanished.
    Sse::new(events).keep_alive(KeepAlive::new().interval(Duration::from_secs(5)))
}

/// `data:` of a serialisable value; serialisation of these plain structs cannot fail.
pub fn json_event(name: Option<&str>, value: &impl serde::Serialize) -> Event {
    let data = serde_json::to_string(value).unwrap_or_else(|e| {
        format!("{{\"error\":{{\"code\":\"internal_error\",\"message\":\"cannot serialise an event: {e}\"}}}}")
    });
    let event = Event::default().data(data);
    match name {
        Some(name) => event.event(name),
        None => event,
    }
}
