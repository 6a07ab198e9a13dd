//! The command lifecycle of a session: `command_start` (validation, preemption of the command in
//! flight), its audio as it arrives, `command_end`, `cancel`, and what follows a command.

use std::time::{Duration, Instant};

use super::super::audio_in::AudioStream;
use super::super::protocol::{CommandStart, ErrorCode, ServerEvent, WsError};
use super::super::steps::Step;
use super::Connection;
use crate::audio::wav::{AudioError, AudioLimits};
use crate::pipeline::request::PlanInputs;
use crate::pipeline::session::{CommandSpec, PrefixSpec, SessionStep};
use crate::plan::timing::InputTimes;
use crate::server::validation::{check_ego, check_options, check_text};

/// The command between `command_start` and its plan (or cancellation, or error).
pub(super) struct Command {
    pub(super) id: String,
    audio: AudioStream,
    /// The rate a WAV header must have (`sample_rate` of `command_start`).
    declared_rate_hz: Option<u32>,
    prefix: PrefixSpec,
    spec: Option<CommandSpec>,
    timeout: Duration,
    pub(super) ended_at: Option<Instant>,
    pub(super) first_token_at: Option<Instant>,
    /// `command_end`'s `timestamp`: when the user stopped speaking, on the client's clock.
    pub(super) speech_end_timestamp_s: Option<f64>,
}

fn check_command_text(start: &CommandStart, limits: &crate::server::Limits) -> Result<(), WsError> {
    check_text(limits, [start.prompt.as_deref(), start.system.as_deref()])?;
    if start.prompt.as_deref().is_some_and(|p| p.trim().is_empty()) {
        return Err(WsError::new(ErrorCode::Unprocessable, "prompt is empty"));
    }
    if start.options.fps.is_some() {
        return Err(WsError::new(
            ErrorCode::Unprocessable,
            "options.fps applies to frame sequences, which sessions do not send",
        ));
    }
    Ok(())
}

fn audio_error(e: AudioError) -> WsError {
    let code = match &e {
        AudioError::TooLong { .. } => ErrorCode::AudioTooLong,
        AudioError::UnsupportedFormat { .. } => ErrorCode::UnsupportedMediaType,
        _ => ErrorCode::Unprocessable,
    };
    WsError::new(code, e.to_string())
}

impl Connection {
    pub(super) fn command_start(
        &mut self,
        start: CommandStart,
    ) -> Result<(), (Option<String>, WsError)> {
        let id = start.id.clone();
        let invalid = |e: WsError| (Some(id.clone()), e);
        if id.is_empty() || id.len() > 128 {
            return Err(invalid(WsError::new(
                ErrorCode::InvalidMessage,
                "`id` must have 1 to 128 characters",
            )));
        }
        self.check_ready().map_err(invalid)?;
        let checked =
            check_options(&start.options, &self.app.limits).map_err(|e| invalid(e.into()))?;
        check_command_text(&start, &self.app.limits).map_err(invalid)?;
        let ego = check_ego(start.ego).map_err(|e| invalid(e.into()))?;
        let audio_limits = AudioLimits {
            max_duration_s: self.limits.max_audio_s,
            ..AudioLimits::default()
        };
        let audio = AudioStream::new(
            start.audio_format,
            start.sample_rate,
            start.channels,
            audio_limits,
            &format!("command {id} audio"),
        )
        .map_err(|e| invalid(audio_error(e)))?;
        if let Some(old) = self.command.take() {
            self.steps.drop_command(&old.id);
            self.send(ServerEvent::Cancelled { id: old.id });
        }
        self.failed = None;
        let options = checked.options;
        self.defaults = PrefixSpec {
            frame: None,
            system: start.system.clone(),
            min_pixels: options.min_pixels,
            max_pixels: options.max_pixels,
        };
        let prefix = PrefixSpec {
            frame: self.frames.back().cloned(),
            ..self.defaults.clone()
        };
        let timeout = checked.deadline.saturating_duration_since(Instant::now());
        // The plan is made from the command's frame: its timestamp, and its ego state unless the
        // command brings a newer one.
        let frame = prefix.frame.as_ref();
        let inputs = PlanInputs {
            ego: ego.or_else(|| frame.and_then(|f| f.ego.clone())),
            times: InputTimes {
                frame_timestamp_s: frame.map(|f| f.timestamp_s),
                speech_end_timestamp_s: None,
            },
        };
        let spec = CommandSpec {
            input_rate_hz: 0,
            prompt: start.prompt,
            options,
            inputs,
        };
        let mut command = Command {
            id: id.clone(),
            audio,
            declared_rate_hz: start.sample_rate,
            prefix,
            spec: Some(spec),
            timeout,
            ended_at: None,
            first_token_at: None,
            speech_end_timestamp_s: None,
        };
        self.prefix_frame = command.prefix.frame.as_ref().map(|f| f.seq);
        self.send(ServerEvent::Accepted { id: id.clone() });
        if command.audio.sample_rate_hz().is_none() {
            // A WAV stream: prefill the prefix now, open the command once its header tells the rate.
            self.steps.push(Step {
                step: SessionStep::Prefix(command.prefix.clone()),
                command: Some(id.clone()),
                deadline: None,
            });
        } else {
            self.open_command(&mut command).map_err(invalid)?;
        }
        self.command = Some(command);
        Ok(())
    }

    /// Queues the model's `Start` once the input rate is known.
    fn open_command(&mut self, command: &mut Command) -> Result<(), WsError> {
        let (Some(rate), Some(mut spec)) = (command.audio.sample_rate_hz(), command.spec.take())
        else {
            return Ok(());
        };
        if let Some(declared) = command.declared_rate_hz {
            if declared != rate {
                return Err(WsError::new(
                    ErrorCode::Unprocessable,
                    format!("the WAV header says {rate} Hz, `command_start` said {declared} Hz"),
                ));
            }
        }
        spec.input_rate_hz = rate;
        self.steps.push(Step {
            step: SessionStep::Start {
                prefix: command.prefix.clone(),
                command: Box::new(spec),
            },
            command: Some(command.id.clone()),
            deadline: None,
        });
        Ok(())
    }

    pub(super) fn on_audio(&mut self, bytes: &[u8]) -> Result<(), WsError> {
        let Some(mut command) = self.command.take() else {
            return Ok(());
        };
        let result = command
            .audio
            .push(bytes)
            .map_err(audio_error)
            .and_then(|samples| {
                self.open_command(&mut command)?;
                if !samples.is_empty() {
                    self.steps.push(Step {
                        step: SessionStep::Audio(samples),
                        command: Some(command.id.clone()),
                        deadline: None,
                    });
                }
                Ok(())
            });
        self.command = Some(command);
        result
    }

    pub(super) fn command_end(&mut self, id: String, timestamp: Option<f64>) {
        if self.failed.as_deref() == Some(id.as_str()) {
            self.failed = None;
            return;
        }
        if self.receiving_id().as_deref() != Some(id.as_str()) {
            let e = WsError::new(
                ErrorCode::UnknownCommand,
                format!("no command {id:?} is receiving audio"),
            );
            return self.send(e.event(Some(id)));
        }
        let finished = self
            .command
            .as_ref()
            .map(|c| c.audio.finish().map_err(audio_error));
        if let Some(Err(e)) = finished {
            self.fail_command(id, e);
            self.failed = None;
            return;
        }
        if timestamp.is_some_and(|t| !t.is_finite()) {
            let e = WsError::new(
                ErrorCode::InvalidMessage,
                "`timestamp` must be a finite number",
            );
            self.fail_command(id, e);
            self.failed = None;
            return;
        }
        if let Some(command) = self.command.as_mut() {
            let now = Instant::now();
            command.ended_at = Some(now);
            command.speech_end_timestamp_s = timestamp;
            self.steps.push(Step {
                step: SessionStep::End,
                command: Some(id),
                deadline: Some(now + command.timeout),
            });
        }
    }

    pub(super) fn cancel(&mut self, id: String) {
        match self.command.as_ref() {
            Some(c) if c.id == id => {
                self.steps.drop_command(&id);
                self.steps.push(Step {
                    step: SessionStep::Cancel,
                    command: None,
                    deadline: None,
                });
                self.command = None;
                self.send(ServerEvent::Cancelled { id });
                self.after_command();
            }
            _ => {
                let e = WsError::new(
                    ErrorCode::UnknownCommand,
                    format!("no command {id:?} is open"),
                );
                self.send(e.event(Some(id)));
            }
        }
    }

    /// The open command's id while its audio is still arriving.
    pub(super) fn receiving_id(&self) -> Option<String> {
        self.command
            .as_ref()
            .filter(|c| c.ended_at.is_none())
            .map(|c| c.id.clone())
    }

    /// Answers `error` for the open command `id` and forgets it.
    pub(super) fn fail_command(&mut self, id: String, e: WsError) {
        if self.command.as_ref().is_some_and(|c| c.id == id) {
            let receiving = self.receiving_id().is_some();
            self.command = None;
            self.steps.drop_command(&id);
            if receiving {
                self.failed = Some(id.clone());
            }
            self.send(e.event(Some(id)));
            self.after_command();
        }
    }

    /// After a command: a frame that arrived meanwhile is prefilled for the next one.
    pub(super) fn after_command(&mut self) {
        if let Some(code) = self.closing_after_command() {
            return self.close(code, "server shutting down");
        }
        let latest = self.frames.back().map(|f| f.seq);
        if latest.is_some() && latest != self.prefix_frame {
            self.prefill_latest_frame();
        }
    }
}
