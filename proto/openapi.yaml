openapi: 3.1.0
info:
  title: echovla HTTP API
  version: 0.1.0
  summary: Driving plans from a camera image and a spoken command, on a Qwen2.5-Omni-based VLA.
  description: |
    Every error is a JSON `Error` body. Status codes: 400 malformed request (syntax, encoding,
    unknown or missing fields), 401 API key missing or wrong, 413 a limit exceeded (body, audio duration, image pixels, frames,
    text), 415 wrong Content-Type or unsupported media format, 422 well-formed but unusable (corrupt
    media, options or ego state out of range; `infeasible_plan` when the server rejects plans that fail
    their kinematic check, `--on-infeasible reject`), 429 queue full (with `Retry-After`), 503 model loading, failed or
    server draining, 504 the request's deadline passed, 500 only for the server's own faults.
    Every response carries `x-request-id` (the client's, if it sent one).

    With an API key configured (`--api-key` / `ECHOVLA_API_KEY`) every route but `/health` (the
    `/v1/stream` WebSocket upgrade included) needs `Authorization: Bearer <key>`; without it the
    answer is 401 `unauthorized` with `WWW-Authenticate: Bearer`. CORS headers are sent only for the
    origins given with `--cors-origin`.

    Streaming responses are Server-Sent Events. An operation's `x-sse-events` maps each SSE event
    name (`message` when the event has no name) to the schema of its `data`; `x-sse-terminator` is
    a literal final `data` line.
  license:
    name: Apache-2.0
    identifier: Apache-2.0
servers:
  - url: http://127.0.0.1:8080
security:
  - {}
  - apiKey: []
paths:
  /v1/plan:
    post:
      operationId: createPlan
      summary: Plan a trajectory from a camera image (or frames), a spoken command and optional text.
      description: |
        A plan needs a command: `audio` (the spoken command) or a non-empty text `prompt`. A spoken
        command also needs the camera (`image` or `frame` parts / `frames`). The text-only mode is a
        `prompt` without `audio`: the camera is then optional. Anything else is 422 `unprocessable`
        with a message naming what is missing.
      parameters:
        - name: stream
          in: query
          required: false
          description: Stream token deltas as Server-Sent Events, then the final plan event.
          schema:
            type: boolean
            default: false
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              $ref: '#/components/schemas/PlanMultipart'
            encoding:
              options:
                contentType: application/json
          application/json:
            schema:
              $ref: '#/components/schemas/PlanJsonRequest'
      responses:
        '401': { $ref: '#/components/responses/Unauthorized' }
        '200':
          description: The generated text and its parsed plan (or, with `stream=true`, an event stream).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/PlanResponse'
            text/event-stream:
              schema:
                description: Each event of the stream; its `data` is JSON of the schema `x-sse-events` names for its `event`.
                $ref: '#/components/schemas/PlanSseEvent'
          x-sse-events:
            token:
              $ref: '#/components/schemas/PlanTokenEvent'
            plan:
              $ref: '#/components/schemas/PlanResponse'
            error:
              $ref: '#/components/schemas/Error'
        '400': { $ref: '#/components/responses/BadRequest' }
        '413': { $ref: '#/components/responses/TooLarge' }
        '415': { $ref: '#/components/responses/UnsupportedMediaType' }
        '422': { $ref: '#/components/responses/Unprocessable' }
        '429': { $ref: '#/components/responses/QueueFull' }
        '500': { $ref: '#/components/responses/Internal' }
        '503': { $ref: '#/components/responses/Unavailable' }
        '504': { $ref: '#/components/responses/DeadlineExceeded' }
  /v1/chat/completions:
    post:
      operationId: createChatCompletion
      summary: OpenAI-compatible chat completions (text, image_url data URLs, input_audio WAV).
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/ChatCompletionRequest'
      responses:
        '401': { $ref: '#/components/responses/Unauthorized' }
        '200':
          description: A chat completion (or, with `stream` true, chunks ending in `[DONE]`).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChatCompletion'
            text/event-stream:
              schema:
                description: Each event of the stream; its `data` is JSON of the schema `x-sse-events` names, or the terminator.
                $ref: '#/components/schemas/ChatSseEvent'
          x-sse-events:
            message:
              oneOf:
                - $ref: '#/components/schemas/ChatCompletionChunk'
                - $ref: '#/components/schemas/Error'
          x-sse-terminator: '[DONE]'
        '400': { $ref: '#/components/responses/BadRequest' }
        '404': { $ref: '#/components/responses/NotFound' }
        '413': { $ref: '#/components/responses/TooLarge' }
        '415': { $ref: '#/components/responses/UnsupportedMediaType' }
        '422': { $ref: '#/components/responses/Unprocessable' }
        '429': { $ref: '#/components/responses/QueueFull' }
        '500': { $ref: '#/components/responses/Internal' }
        '503': { $ref: '#/components/responses/Unavailable' }
        '504': { $ref: '#/components/responses/DeadlineExceeded' }
  /v1/models:
    get:
      operationId: listModels
      summary: The served model (OpenAI model list).
      responses:
        '401': { $ref: '#/components/responses/Unauthorized' }
        '200':
          description: The model list.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelList'
        '503': { $ref: '#/components/responses/Unavailable' }
  /health:
    get:
      operationId: health
      summary: Liveness; answers while the process runs, also while loading or draining.
      responses:
        '200':
          description: Alive.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /ready:
    get:
      operationId: ready
      summary: Readiness; 200 once the model is loaded, 503 while loading, after a failed load, or draining.
      responses:
        '401': { $ref: '#/components/responses/Unauthorized' }
        '200':
          description: Ready to serve.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
        '503': { $ref: '#/components/responses/Unavailable' }
  /metrics:
    get:
      operationId: metrics
      summary: Prometheus text exposition.
      description: |
        Series: `echovla_http_requests_total{route,status,code}`,
        `echovla_http_request_duration_seconds{route}` (histogram, to the response head),
        `echovla_time_to_first_token_seconds`, `echovla_queue_wait_seconds`,
        `echovla_job_duration_seconds` (histograms), `echovla_generated_tokens_total`,
        `echovla_queue_depth`, `echovla_in_flight` (gauges),
        `echovla_cancellations_total{reason=client_gone|requested|deadline|shutdown}`,
        `echovla_jobs_total{outcome=ok|client_error|server_error|cancelled|panicked}`.
      responses:
        '401': { $ref: '#/components/responses/Unauthorized' }
        '200':
          description: Metrics.
          content:
            text/plain:
              schema:
                type: string
components:
  securitySchemes:
    apiKey:
      type: http
      scheme: bearer
      description: The server's `--api-key`; only when one is configured.
  responses:
    Unauthorized:
      description: An API key is configured and the request did not carry it (`Authorization`).
      headers:
        WWW-Authenticate:
          schema: { type: string, const: Bearer }
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    BadRequest:
      description: Malformed request (syntax, encoding, unknown or missing fields, bad base64, non-UTF-8 text).
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    NotFound:
      description: No such route, or a `model` this server does not serve.
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    TooLarge:
      description: The body, audio duration, image pixels, frame count or text length is over its limit.
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    UnsupportedMediaType:
      description: Wrong Content-Type, or a media format the server does not read.
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    Unprocessable:
      description: Well-formed but unusable (corrupt media, options out of range, a plan request with no command, or a spoken command without a camera image or frames).
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    QueueFull:
      description: The admission queue is full.
      headers:
        Retry-After:
          description: Seconds after which a retry is likely to be admitted.
          schema:
            type: integer
            minimum: 1
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    Internal:
      description: The server's own fault (a contained panic, a compute failure); never caused by input alone.
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    Unavailable:
      description: The model is loading or failed to load, or the server is draining.
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
    DeadlineExceeded:
      description: The request's deadline passed before it finished.
      content:
        application/json:
          schema: { $ref: '#/components/schemas/Error' }
  schemas:
    PlanSseEvent:
      type: object
      description: One Server-Sent Event of a streamed plan, as a client parses it.
      required: [event, data]
      properties:
        event: { type: string, enum: [token, plan, error] }
        data: { type: string }
        id: { type: string }
        retry: { type: integer, minimum: 0 }
    ChatSseEvent:
      type: object
      description: One Server-Sent Event of a streamed chat completion (unnamed, so `message`), as a client parses it.
      required: [data]
      properties:
        event: { type: string, const: message }
        data: { type: string }
        id: { type: string }
        retry: { type: integer, minimum: 0 }
    Error:
      type: object
      additionalProperties: false
      required: [error]
      properties:
        error:
          type: object
          additionalProperties: false
          required: [code, message]
          properties:
            code:
              type: string
              enum: [invalid_request, unauthorized, request_timeout, payload_too_large, unsupported_media_type,
                     unprocessable, infeasible_plan, not_found, model_not_found, method_not_allowed,
                     queue_full, loading, model_unavailable, shutting_down, deadline_exceeded, internal_error]
            message:
              type: string
              minLength: 1
    Options:
      type: object
      additionalProperties: false
      description: Generation options. Greedy decoding unless `temperature` > 0. A null field is the same as an absent one.
      properties:
        max_new_tokens: { type: [integer, 'null'], minimum: 1, description: 'At most the server''s cap (default 1024).' }
        temperature: { type: [number, 'null'], minimum: 0 }
        top_k: { type: [integer, 'null'], minimum: 1 }
        top_p: { type: [number, 'null'], exclusiveMinimum: 0, maximum: 1 }
        repetition_penalty: { type: [number, 'null'], minimum: 1.0e-6, maximum: 1.0e6, description: '1 = none; > 1 discourages repeated tokens.' }
        seed: { type: [integer, 'null'], minimum: 0 }
        ignore_eos: { type: [boolean, 'null'] }
        constrain_cot: { type: [boolean, 'null'], description: "Enforce the canonical chain-of-thought format (default: on for the demo model, off otherwise)." }
        min_pixels: { type: [integer, 'null'], minimum: 1, description: 'At most the server''s --max-resized-pixels (422 otherwise).' }
        max_pixels: { type: [integer, 'null'], minimum: 1, description: 'At most the server''s --max-resized-pixels (422 otherwise).' }
        video_min_pixels: { type: [integer, 'null'], minimum: 1, description: 'At most the server''s --max-resized-pixels (422 otherwise).' }
        video_max_pixels: { type: [integer, 'null'], minimum: 1, description: 'At most the server''s --max-resized-pixels (422 otherwise).' }
        fps: { type: [number, 'null'], exclusiveMinimum: 0, description: Frame rate of `frame` parts. }
        timeout_s: { type: [number, 'null'], exclusiveMinimum: 0, description: 'At most the server''s request timeout (--request-timeout-s); larger values are refused (422).' }
    PlanMultipart:
      type: object
      additionalProperties: false
      properties:
        image:
          type: string
          minLength: 1
          contentMediaType: application/octet-stream
          description: A JPEG, PNG, WebP or BMP camera image.
        frame:
          type: array
          description: Camera frames, oldest first (instead of `image`); repeat the part.
          items:
            type: string
            minLength: 1
            contentMediaType: application/octet-stream
        audio:
          type: string
          minLength: 1
          contentMediaType: audio/wav
          description: The spoken command as a WAV file.
        prompt:
          type: string
          description: Text of the user turn (UTF-8); the model's default driving prompt when absent.
        system:
          type: string
        options:
          $ref: '#/components/schemas/Options'
        ego:
          $ref: '#/components/schemas/EgoState'
        timing:
          $ref: '#/components/schemas/InputTimes'
    PlanJsonRequest:
      type: object
      additionalProperties: false
      description: A null `image`, `audio`, `prompt`, `system` or `ego` is the same as an absent one.
      properties:
        image:
          type: [string, 'null']
          minLength: 1
          description: Base64 (or a `data:` URL) of a JPEG, PNG, WebP or BMP image.
        frames:
          type: array
          items: { type: string, minLength: 1 }
        audio:
          type: [string, 'null']
          minLength: 1
          description: Base64 of a WAV file.
        prompt: { type: [string, 'null'] }
        system: { type: [string, 'null'] }
        options: { $ref: '#/components/schemas/Options' }
        ego:
          oneOf:
            - type: 'null'
            - $ref: '#/components/schemas/EgoState'
        timing: { $ref: '#/components/schemas/InputTimes' }
    PastPoint:
      type: object
      additionalProperties: false
      required: [t, x, 'y']
      properties:
        t: { type: number, minimum: -2, maximum: 0, description: Seconds relative to the frame (strictly increasing). }
        x: { type: number, minimum: -200, maximum: 200, description: Metres forward in the ego frame at the frame. }
        y: { type: number, minimum: -200, maximum: 200, description: Metres left. }
    EgoState:
      type: object
      additionalProperties: false
      description: |
        The car's state when the camera frame was taken, in the ego frame at that time (x forward,
        y left). Rendered into the driving prompt (models/prompts/driving_user.jinja) and the start of
        the plan's kinematic check. Values outside the ranges are refused with 422.
      required: [speed_mps, acceleration_mps2, yaw_rate_rps]
      properties:
        speed_mps: { type: number, minimum: 0, maximum: 70 }
        acceleration_mps2: { type: number, minimum: -15, maximum: 15, description: Longitudinal; negative when braking. }
        yaw_rate_rps: { type: number, minimum: -2, maximum: 2, description: Positive when turning left. }
        past_trajectory:
          type: [array, 'null']
          maxItems: 51
          description: Up to 2 s of past positions, oldest first.
          items: { $ref: '#/components/schemas/PastPoint' }
        navigation:
          type: [string, 'null']
          minLength: 1
          maxLength: 256
          description: One line from the navigation system, e.g. "turn left in 80 m".
    InputTimes:
      type: object
      additionalProperties: false
      description: Capture times of the inputs on the client's clock, echoed in `plan.timing`.
      properties:
        frame_timestamp_s: { type: [number, 'null'], description: The camera frame (the last one of `frame` parts). }
        speech_end_timestamp_s: { type: [number, 'null'], description: When the user stopped speaking. }
    PlanTiming:
      type: object
      additionalProperties: false
      description: |
        What the plan was made from, in time: waypoint `t` counts from the camera frame, so waypoint
        k is due at `frame_timestamp_s + t_k` on the client's clock. Null where the client gave no
        timestamp (or the request had no audio).
      required: [frame_timestamp_s, speech_end_timestamp_s, speech_duration_s]
      properties:
        frame_timestamp_s: { type: [number, 'null'] }
        speech_end_timestamp_s: { type: [number, 'null'] }
        speech_duration_s: { type: [number, 'null'], minimum: 0 }
    KinematicLimits:
      type: object
      additionalProperties: false
      description: The limits the check applied (flags of `echovla serve`; defaults in docs/server.md).
      required: [max_speed_mps, max_acceleration_mps2, max_deceleration_mps2, max_jerk_mps3,
                 max_lateral_acceleration_mps2, max_yaw_rate_rps, max_curvature_per_m, min_heading_step_m]
      properties:
        max_speed_mps: { type: number, exclusiveMinimum: 0 }
        max_acceleration_mps2: { type: number, exclusiveMinimum: 0 }
        max_deceleration_mps2: { type: number, exclusiveMinimum: 0 }
        max_jerk_mps3: { type: number, exclusiveMinimum: 0 }
        max_lateral_acceleration_mps2: { type: number, exclusiveMinimum: 0 }
        max_yaw_rate_rps: { type: number, exclusiveMinimum: 0 }
        max_curvature_per_m: { type: number, exclusiveMinimum: 0 }
        min_heading_step_m: { type: number, exclusiveMinimum: 0 }
    Violation:
      type: object
      additionalProperties: false
      required: [kind, step, t, value, limit, unit]
      properties:
        kind:
          type: string
          enum: [speed, longitudinal_acceleration, longitudinal_jerk, lateral_acceleration, curvature, heading_change]
        step: { type: integer, minimum: 1, description: The waypoint (1-based) ending the interval. }
        t: { type: number, minimum: 0, description: Time of the finite difference, seconds after the frame. }
        value: { type: number, description: Signed where the quantity has a sign. }
        limit: { type: number, description: The limit passed, with the value's sign. }
        unit: { type: string, enum: [m/s, m/s^2, m/s^3, 1/m, rad] }
    PlanChecks:
      type: object
      additionalProperties: false
      description: The kinematic check of the waypoints, from the ego state (`initial_state` ego) or from rest.
      required: [feasible, initial_state, violations, limits]
      properties:
        feasible: { type: boolean }
        initial_state: { type: string, enum: [ego, rest] }
        violations:
          type: array
          items: { $ref: '#/components/schemas/Violation' }
        limits: { $ref: '#/components/schemas/KinematicLimits' }
    ClampedPlan:
      type: object
      additionalProperties: false
      description: A trajectory pulled within the limits (`--on-infeasible clamp`), beside the model's, with its own check.
      required: [waypoints, checks]
      properties:
        waypoints:
          type: array
          items: { $ref: '#/components/schemas/Waypoint' }
        checks: { $ref: '#/components/schemas/PlanChecks' }
    Usage:
      type: object
      additionalProperties: false
      required: [prompt_tokens, completion_tokens, total_tokens]
      properties:
        prompt_tokens: { type: integer, minimum: 0 }
        completion_tokens: { type: integer, minimum: 0 }
        total_tokens: { type: integer, minimum: 0 }
    Timings:
      type: object
      description: Where the request's time went, in milliseconds (may grow new fields).
      required: [preprocess_ms, audio_encoder_ms, vision_encoder_ms, prefill_ms, ttft_ms, decode_tokens_per_s, total_ms]
      properties:
        preprocess_ms: { type: number, minimum: 0 }
        audio_encoder_ms: { type: number, minimum: 0 }
        vision_encoder_ms: { type: number, minimum: 0 }
        prefill_ms: { type: number, minimum: 0 }
        prefix_cached_tokens: { type: integer, minimum: 0, description: Prompt tokens restored from the prefix cache instead of prefilled. }
        ttft_ms: { type: number, minimum: 0 }
        decode_tokens_per_s: { type: number, minimum: 0 }
        total_ms: { type: number, minimum: 0 }
    FinishReason:
      type: string
      enum: [stop, length, cancelled]
    Frame:
      type: string
      enum: [x_forward_y_left, x_right_y_forward]
    Waypoint:
      type: object
      additionalProperties: false
      required: [t, x, 'y']  # quoted: YAML 1.1 readers take a bare y for true
      properties:
        t: { type: number, description: Seconds after the camera frame the plan was made from. }
        x: { type: number, description: Metres. }
        y: { type: number, description: Metres. }
    FeatureRange:
      type: object
      description: The range a feature is normalised over (its value at `lo` maps to 0, at `hi` to 1).
      required: [lo, hi]
      properties:
        lo: { type: number }
        hi: { type: number }
    ArousalReport:
      type: object
      description: The paper's acoustic arousal of the input audio and its features.
      required: [arousal, rms_energy, f0_hz, voiced_fraction, tempo_bpm, spectral_centroid_hz, duration_s]
      properties:
        arousal: { type: number, minimum: 0, maximum: 1 }
        rms_energy: { type: number, minimum: 0 }
        f0_hz: { type: number, minimum: 0 }
        voiced_fraction: { type: number, minimum: 0, maximum: 1 }
        tempo_bpm: { type: number, minimum: 0 }
        spectral_centroid_hz: { type: number, minimum: 0 }
        duration_s: { type: number, minimum: 0 }
        normalised:
          type: object
          properties:
            rms: { type: number }
            f0: { type: number }
            tempo: { type: number }
            centroid: { type: number }
        ranges:
          type: object
          additionalProperties: { $ref: '#/components/schemas/FeatureRange' }
    Plan:
      type: object
      description: |
        The chain of thought parsed into fields (shared/COT_FORMAT.md). Either `waypoints` or
        `error` is set. May grow new fields.
      required: [reasoning, frame, source_frame, warnings]
      properties:
        reasoning: { type: string }
        audio_analysis: { type: string }
        emotion: { type: string, enum: [normal, urgent, hesitant] }
        arousal: { type: number, minimum: 0, maximum: 1 }
        meta_action: { type: string }
        waypoints:
          type: array
          items: { $ref: '#/components/schemas/Waypoint' }
        frame: { $ref: '#/components/schemas/Frame' }
        source_frame: { $ref: '#/components/schemas/Frame' }
        warnings:
          type: array
          items: { type: string }
        error: { type: string }
        acoustic_arousal: { $ref: '#/components/schemas/ArousalReport' }
        ego: { $ref: '#/components/schemas/EgoState' }
        timing: { $ref: '#/components/schemas/PlanTiming' }
        checks: { $ref: '#/components/schemas/PlanChecks' }
        clamped: { $ref: '#/components/schemas/ClampedPlan' }
    PlanResponse:
      type: object
      additionalProperties: false
      required: [id, object, created, model, text, plan, finish_reason, usage, timings]
      properties:
        id: { type: string, pattern: '^plan-' }
        object: { const: plan }
        created: { type: integer, minimum: 0 }
        model: { type: string, minLength: 1 }
        text: { type: string, description: Everything the model generated. }
        plan: { $ref: '#/components/schemas/Plan' }
        finish_reason: { $ref: '#/components/schemas/FinishReason' }
        usage: { $ref: '#/components/schemas/Usage' }
        timings: { $ref: '#/components/schemas/Timings' }
    PlanTokenEvent:
      type: object
      additionalProperties: false
      required: [text]
      properties:
        text: { type: string, minLength: 1 }
    ChatCompletionRequest:
      type: object
      additionalProperties: false
      required: [messages]
      description: |
        OpenAI's chat-completions request. Parameters the model cannot honour (`n` > 1, `stop`,
        penalties, logprobs, tools, response formats other than text, audio output) are accepted at
        their neutral value and refused with 422 otherwise. Extensions: `top_k`,
        `repetition_penalty`, `ignore_eos`, `constrain_cot`, `ego` (rendered by the driving template
        before the last user message's content; the start of the plan's kinematic check).
      properties:
        model: { type: [string, 'null'], description: 'The served model id (or absent / null: the served model).' }
        messages:
          type: array
          minItems: 1
          items: { $ref: '#/components/schemas/ChatMessage' }
        stream: { type: [boolean, 'null'] }
        stream_options:
          type: [object, 'null']
          additionalProperties: false
          properties:
            include_usage: { type: boolean }
        max_tokens: { type: [integer, 'null'], minimum: 1 }
        max_completion_tokens: { type: [integer, 'null'], minimum: 1 }
        temperature: { type: [number, 'null'], minimum: 0 }
        top_p: { type: [number, 'null'], exclusiveMinimum: 0, maximum: 1 }
        seed: { type: [integer, 'null'], minimum: 0 }
        n: { type: [integer, 'null'], const: 1 }
        stop: {}
        presence_penalty: { type: [number, 'null'] }
        frequency_penalty: { type: [number, 'null'] }
        logprobs: { type: [boolean, 'null'] }
        top_logprobs: { type: [integer, 'null'] }
        logit_bias: { type: [object, 'null'] }
        response_format: {}
        tools: { type: [array, 'null'] }
        tool_choice: {}
        parallel_tool_calls: { type: [boolean, 'null'] }
        modalities: { type: [array, 'null'], items: { type: string } }
        user: { type: [string, 'null'] }
        metadata: {}
        store: { type: [boolean, 'null'] }
        service_tier: { type: [string, 'null'] }
        top_k: { type: [integer, 'null'], minimum: 1 }
        repetition_penalty: { type: [number, 'null'], minimum: 1.0e-6, maximum: 1.0e6 }
        ignore_eos: { type: [boolean, 'null'] }
        constrain_cot: { type: [boolean, 'null'] }
        ego:
          oneOf:
            - type: 'null'
            - $ref: '#/components/schemas/EgoState'
    ChatMessage:
      type: object
      additionalProperties: false
      required: [role, content]
      properties:
        role: { type: string, enum: [system, developer, user, assistant] }
        name: { type: [string, 'null'] }
        content:
          oneOf:
            - type: string
            - type: array
              items: { $ref: '#/components/schemas/ContentPart' }
    ContentPart:
      oneOf:
        - type: object
          additionalProperties: false
          required: [type, text]
          properties:
            type: { const: text }
            text: { type: string }
        - type: object
          additionalProperties: false
          required: [type, image_url]
          properties:
            type: { const: image_url }
            image_url:
              type: object
              additionalProperties: false
              required: [url]
              properties:
                url: { type: string, pattern: '^data:image/[^;]+;base64,', description: 'A data: URL; nothing is fetched.' }
                detail: { type: [string, 'null'] }
        - type: object
          additionalProperties: false
          required: [type, input_audio]
          properties:
            type: { const: input_audio }
            input_audio:
              type: object
              additionalProperties: false
              required: [data, format]
              properties:
                data: { type: string, description: Base64 of a WAV file. }
                format: { const: wav }
    ChatCompletion:
      type: object
      additionalProperties: false
      required: [id, object, created, model, choices, usage, plan, timings]
      properties:
        id: { type: string, pattern: '^chatcmpl-' }
        object: { const: chat.completion }
        created: { type: integer, minimum: 0 }
        model: { type: string, minLength: 1 }
        choices:
          type: array
          minItems: 1
          maxItems: 1
          items:
            type: object
            additionalProperties: false
            required: [index, message, finish_reason, logprobs]
            properties:
              index: { const: 0 }
              message:
                type: object
                additionalProperties: false
                required: [role, content]
                properties:
                  role: { const: assistant }
                  content: { type: string }
              finish_reason: { type: string, enum: [stop, length] }
              logprobs: { type: 'null' }
        usage: { $ref: '#/components/schemas/Usage' }
        plan: { $ref: '#/components/schemas/Plan' }
        timings: { $ref: '#/components/schemas/Timings' }
    ChatCompletionChunk:
      type: object
      additionalProperties: false
      description: |
        The first chunk carries `delta.role`; content chunks `delta.content`; the last choice chunk
        `finish_reason`, `plan` and `timings`; with `stream_options.include_usage` a final chunk has
        no choices and the usage.
      required: [id, object, created, model, choices, usage]
      properties:
        id: { type: string, pattern: '^chatcmpl-' }
        object: { const: chat.completion.chunk }
        created: { type: integer, minimum: 0 }
        model: { type: string, minLength: 1 }
        choices:
          type: array
          maxItems: 1
          items:
            type: object
            additionalProperties: false
            required: [index, delta, finish_reason, logprobs]
            properties:
              index: { const: 0 }
              delta:
                type: object
                additionalProperties: false
                properties:
                  role: { const: assistant }
                  content: { type: string }
              finish_reason: { type: [string, 'null'], enum: [stop, length, null] }
              logprobs: { type: 'null' }
        usage:
          oneOf:
            - type: 'null'
            - $ref: '#/components/schemas/Usage'
        plan: { $ref: '#/components/schemas/Plan' }
        timings: { $ref: '#/components/schemas/Timings' }
    ModelList:
      type: object
      additionalProperties: false
      required: [object, data]
      properties:
        object: { const: list }
        data:
          type: array
          items:
            type: object
            additionalProperties: false
            required: [id, object, created, owned_by]
            properties:
              id: { type: string, minLength: 1 }
              object: { const: model }
              created: { type: integer, minimum: 0 }
              owned_by: { type: string }
    Health:
      type: object
      additionalProperties: false
      required: [status]
      properties:
        status: { const: ok }
    Ready:
      type: object
      additionalProperties: false
      required: [status, model]
      properties:
        status: { const: ready }
        model: { type: string, minLength: 1 }
