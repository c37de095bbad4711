openapi: 3.1.0
info:
  title: APIVOT planner service
  description: 'POST an observation (image, goal, objects) and get APIVOT''s interleaved
    language / visual-thought trace and a parsed, validated plan. Errors are `{"error":
    {"code", "message", "field"}}`.'
  version: 0.1.0
paths:
  /health:
    get:
      tags:
      - ops
      summary: Health
      description: Alive (answers while planners load). Never needs the API key.
      operationId: health_health_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/HealthResponse'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
      security: []
  /ready:
    get:
      tags:
      - ops
      summary: Ready
      description: 'Every planner loaded and warmed; 503 until then. `in_flight`:
        each planner''s admitted calls.'
      operationId: ready_ready_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ReadyResponse'
        '401':
          description: 'error codes: unauthorized'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
  /planners:
    get:
      tags:
      - plan
      summary: Planners
      description: The hosted planners and the default one.
      operationId: planners_planners_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/PlannersResponse'
        '401':
          description: 'error codes: unauthorized'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
  /version:
    get:
      tags:
      - ops
      summary: Version
      description: Package versions and the compute device.
      operationId: version_version_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/VersionResponse'
        '401':
          description: 'error codes: unauthorized'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
  /metrics:
    get:
      tags:
      - ops
      summary: Prometheus Metrics
      description: 'Prometheus text format: requests by route/planner/status, latency
        histograms, tokens, calls in flight.'
      operationId: prometheus_metrics_metrics_get
      responses:
        '200':
          description: Successful Response
        '401':
          description: 'error codes: unauthorized'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
  /plan:
    post:
      tags:
      - plan
      summary: Plan
      description: Plan for one observation. A model answer that does not parse is
        still a 200, with `invalid_actions`.
      operationId: plan_plan_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/PlanRequest'
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/PlanResponse'
            text/event-stream:
              schema:
                type: string
                description: 'With "stream": true: server-sent events `trace` (TraceDelta),
                  `visual_thought` (VisualThoughtEvent), then `plan` (PlanResponse)
                  or `error` (StreamError), each `data:` one JSON object.'
        '400':
          description: 'error codes: invalid_json, invalid_image, unsupported_image_format,
            image_too_large, unsupported_feature'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          description: 'error codes: unauthorized'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '404':
          description: 'error codes: not_found, unknown_planner'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '408':
          description: 'error codes: header_timeout, body_timeout'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '413':
          description: 'error codes: body_too_large'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '415':
          description: 'error codes: unsupported_media_type'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '422':
          description: 'error codes: invalid_request, unknown_field, missing_field,
            unrecognized_prompt, prompt_too_long'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '504':
          description: 'error codes: deadline_exceeded'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
  /v1/models:
    get:
      tags:
      - openai
      summary: List Models
      description: The hosted planners, as OpenAI model cards.
      operationId: list_models_v1_models_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelList'
        '401':
          description: 'error codes: unauthorized'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
  /v1/chat/completions:
    post:
      tags:
      - openai
      summary: Chat Completions
      description: 'One planner call in OpenAI''s chat shape: `model` names the planner,
        the message holds the seed''s prompt.'
      operationId: chat_completions_v1_chat_completions_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/ChatCompletionRequest'
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChatCompletion'
        '400':
          description: 'error codes: invalid_json, invalid_image, unsupported_image_format,
            image_too_large, unsupported_feature'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '401':
          description: 'error codes: unauthorized'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '404':
          description: 'error codes: not_found, unknown_planner'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '408':
          description: 'error codes: header_timeout, body_timeout'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '413':
          description: 'error codes: body_too_large'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '415':
          description: 'error codes: unsupported_media_type'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '422':
          description: 'error codes: invalid_request, unknown_field, missing_field,
            unrecognized_prompt, prompt_too_long'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '500':
          description: 'error codes: internal_error'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '503':
          description: 'error codes: queue_full, not_ready, shutting_down'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
        '504':
          description: 'error codes: deadline_exceeded'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ErrorBody'
components:
  schemas:
    Action:
      properties:
        op:
          type: string
          enum:
          - open
          - pick
          - place
          title: Op
        object:
          type: string
          title: Object
        target:
          anyOf:
          - type: string
          - type: 'null'
          title: Target
        point:
          anyOf:
          - prefixItems:
            - type: number
            - type: number
            type: array
            maxItems: 2
            minItems: 2
          - type: 'null'
          title: Point
      type: object
      required:
      - op
      - object
      title: Action
      description: 'A parsed, validated primitive: open(obj) | pick(obj) | place(obj,
        target, u, v).'
    AssistantMessage:
      properties:
        role:
          type: string
          const: assistant
          title: Role
          default: assistant
        content:
          type: string
          title: Content
      type: object
      required:
      - content
      title: AssistantMessage
    ChatCompletion:
      properties:
        id:
          type: string
          title: Id
        object:
          type: string
          const: chat.completion
          title: Object
          default: chat.completion
        created:
          type: integer
          title: Created
        model:
          type: string
          title: Model
        system_fingerprint:
          type: string
          title: System Fingerprint
        choices:
          items:
            $ref: '#/components/schemas/Choice'
          type: array
          title: Choices
        usage:
          $ref: '#/components/schemas/ChatUsage'
      type: object
      required:
      - id
      - created
      - model
      - system_fingerprint
      - choices
      - usage
      title: ChatCompletion
    ChatCompletionRequest:
      properties:
        model:
          type: string
          maxLength: 128
          minLength: 1
          title: Model
        messages:
          items:
            $ref: '#/components/schemas/ChatMessage'
          type: array
          maxItems: 64
          minItems: 1
          title: Messages
        temperature:
          anyOf:
          - type: number
            maximum: 2.0
            minimum: 0.0
          - type: 'null'
          title: Temperature
        top_p:
          anyOf:
          - type: number
            maximum: 1.0
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Top P
        max_tokens:
          anyOf:
          - type: integer
            maximum: 8192.0
            minimum: 1.0
          - type: 'null'
          title: Max Tokens
        max_completion_tokens:
          anyOf:
          - type: integer
            maximum: 8192.0
            minimum: 1.0
          - type: 'null'
          title: Max Completion Tokens
        seed:
          anyOf:
          - type: integer
            maximum: 9.223372036854776e+18
            minimum: 0.0
          - type: 'null'
          title: Seed
        n:
          type: integer
          title: N
          default: 1
        stream:
          type: boolean
          title: Stream
          default: false
        stream_options:
          anyOf:
          - $ref: '#/components/schemas/StreamOptions'
          - type: 'null'
        mode:
          anyOf:
          - type: string
            enum:
            - adaptive
            - always
            - never
            - oracle
          - type: 'null'
          title: Mode
        max_reasoning_tokens:
          anyOf:
          - type: integer
            maximum: 8192.0
            minimum: 1.0
          - type: 'null'
          title: Max Reasoning Tokens
      type: object
      required:
      - model
      - messages
      title: ChatCompletionRequest
    ChatMessage:
      properties:
        role:
          type: string
          title: Role
        content:
          anyOf:
          - type: string
          - items:
              $ref: '#/components/schemas/ContentPart'
            type: array
          - type: 'null'
          title: Content
      type: object
      required:
      - role
      title: ChatMessage
    ChatUsage:
      properties:
        prompt_tokens:
          type: integer
          title: Prompt Tokens
        completion_tokens:
          type: integer
          title: Completion Tokens
        total_tokens:
          type: integer
          title: Total Tokens
        completion_tokens_details:
          $ref: '#/components/schemas/CompletionTokensDetails'
      type: object
      required:
      - prompt_tokens
      - completion_tokens
      - total_tokens
      - completion_tokens_details
      title: ChatUsage
    CheckpointIdentity:
      properties:
        name:
          type: string
          title: Name
        hash:
          type: string
          title: Hash
      type: object
      required:
      - name
      - hash
      title: CheckpointIdentity
    Choice:
      properties:
        index:
          type: integer
          title: Index
          default: 0
        message:
          $ref: '#/components/schemas/AssistantMessage'
        finish_reason:
          type: string
          enum:
          - stop
          - length
          title: Finish Reason
      type: object
      required:
      - message
      - finish_reason
      title: Choice
    CompletionTokensDetails:
      properties:
        reasoning_tokens:
          type: integer
          title: Reasoning Tokens
      type: object
      required:
      - reasoning_tokens
      title: CompletionTokensDetails
    ContentPart:
      properties:
        type:
          type: string
          title: Type
        text:
          anyOf:
          - type: string
          - type: 'null'
          title: Text
        image_url:
          anyOf:
          - $ref: '#/components/schemas/ImageURL'
          - type: 'null'
      type: object
      required:
      - type
      title: ContentPart
    ErrorBody:
      properties:
        error:
          $ref: '#/components/schemas/ErrorDetail'
      type: object
      required:
      - error
      title: ErrorBody
    ErrorDetail:
      properties:
        code:
          type: string
          title: Code
        message:
          type: string
          title: Message
        field:
          anyOf:
          - type: string
          - type: 'null'
          title: Field
      type: object
      required:
      - code
      - message
      title: ErrorDetail
    HealthResponse:
      properties:
        status:
          type: string
          title: Status
          default: ok
      type: object
      title: HealthResponse
    ImageURL:
      properties:
        url:
          type: string
          title: Url
      type: object
      required:
      - url
      title: ImageURL
    InvalidAction:
      properties:
        line:
          type: string
          title: Line
        reason:
          type: string
          title: Reason
      type: object
      required:
      - line
      - reason
      title: InvalidAction
      description: An answer line that did not parse or validate, with the reason.
        Never dropped silently.
    Latent:
      properties:
        step:
          anyOf:
          - type: integer
          - type: 'null'
          title: Step
        shape:
          prefixItems:
          - type: integer
          - type: integer
          type: array
          maxItems: 2
          minItems: 2
          title: Shape
        dtype:
          type: string
          const: float32
          title: Dtype
          default: float32
        data:
          type: string
          title: Data
      type: object
      required:
      - shape
      - data
      title: Latent
      description: The latent visual state H (K x d) of one visual thought, little-endian
        float32, base64.
    ModelCard:
      properties:
        id:
          type: string
          title: Id
        object:
          type: string
          const: model
          title: Object
          default: model
        created:
          type: integer
          title: Created
          default: 0
        owned_by:
          type: string
          title: Owned By
          default: apivot
      type: object
      required:
      - id
      title: ModelCard
    ModelList:
      properties:
        object:
          type: string
          const: list
          title: Object
          default: list
        data:
          items:
            $ref: '#/components/schemas/ModelCard'
          type: array
          title: Data
      type: object
      required:
      - data
      title: ModelList
    PlanRequest:
      properties:
        planner:
          anyOf:
          - type: string
            maxLength: 128
          - type: 'null'
          title: Planner
          description: 'Hosted planner name; default: the first loaded.'
        goal:
          type: string
          maxLength: 4000
          minLength: 1
          title: Goal
        image:
          type: string
          minLength: 1
          title: Image
          description: 'Base64 PNG or JPEG (a data: URL prefix is accepted).'
        objects:
          items:
            $ref: '#/components/schemas/SceneObject'
          type: array
          maxItems: 256
          minItems: 1
          title: Objects
        constraints:
          items:
            type: string
            maxLength: 500
            minLength: 1
          type: array
          maxItems: 256
          title: Constraints
          description: Symbolic facts, one sentence each (see the harness docs).
        n_arms:
          type: integer
          maximum: 4.0
          minimum: 1.0
          title: N Arms
          default: 1
        actions:
          anyOf:
          - items:
              type: string
              enum:
              - open
              - pick
              - place
            type: array
            maxItems: 3
            minItems: 1
          - type: 'null'
          title: Actions
          description: Override of the primitive set offered to the planner.
        mode:
          type: string
          enum:
          - adaptive
          - always
          - never
          - oracle
          title: Mode
          default: adaptive
        max_new_tokens:
          type: integer
          maximum: 8192.0
          minimum: 1.0
          title: Max New Tokens
          default: 1024
        max_reasoning_tokens:
          anyOf:
          - type: integer
            maximum: 8192.0
            minimum: 1.0
          - type: 'null'
          title: Max Reasoning Tokens
        temperature:
          type: number
          maximum: 2.0
          minimum: 0.0
          title: Temperature
          description: '0: greedy. Any value > 0 is safe; a tiny one samples the argmax
            (greedy).'
          default: 0.0
        top_p:
          type: number
          maximum: 1.0
          exclusiveMinimum: 0.0
          title: Top P
          description: The nucleus always keeps the most likely token.
          default: 1.0
        seed:
          anyOf:
          - type: integer
            maximum: 9.223372036854776e+18
            minimum: 0.0
          - type: 'null'
          title: Seed
        request_id:
          anyOf:
          - type: string
            maxLength: 128
            minLength: 1
            pattern: ^[A-Za-z0-9._:\-]+$
          - type: 'null'
          title: Request Id
        episode_id:
          anyOf:
          - type: string
            maxLength: 128
            minLength: 1
          - type: 'null'
          title: Episode Id
        step:
          anyOf:
          - type: integer
            maximum: 1000000.0
            minimum: 0.0
          - type: 'null'
          title: Step
        return_latents:
          type: boolean
          title: Return Latents
          default: false
        stream:
          type: boolean
          title: Stream
          description: 'Answer as server-sent events (text/event-stream): `trace`
            deltas and a `visual_thought` marker per thought while the planner decodes,
            then `plan` (the response object) or `error`.'
          default: false
        oracle_images:
          anyOf:
          - items:
              type: string
              minLength: 1
            type: array
            maxItems: 32
            minItems: 1
          - type: 'null'
          title: Oracle Images
          description: 'Mode oracle only: base64 PNG/JPEG future images; the i-th
            visual thought''s pads take the planner''s own encoding of the i-th (a
            privileged, ground-truth visual thought).'
      additionalProperties: false
      type: object
      required:
      - goal
      - image
      - objects
      title: PlanRequest
      description: 'One planner call: the current observation of an episode and the
        goal.'
    PlanResponse:
      properties:
        schema_version:
          type: string
          title: Schema Version
          default: '1'
        id:
          type: string
          title: Id
        planner:
          type: string
          title: Planner
        checkpoint:
          $ref: '#/components/schemas/CheckpointIdentity'
        mode:
          type: string
          enum:
          - adaptive
          - always
          - never
          - oracle
          title: Mode
        seed:
          anyOf:
          - type: integer
          - type: 'null'
          title: Seed
        trace:
          type: string
          title: Trace
        steps:
          items:
            $ref: '#/components/schemas/TraceStep'
          type: array
          title: Steps
        actions:
          items:
            $ref: '#/components/schemas/Action'
          type: array
          title: Actions
        invalid_actions:
          items:
            $ref: '#/components/schemas/InvalidAction'
          type: array
          title: Invalid Actions
        finish_reason:
          type: string
          enum:
          - stop
          - length
          title: Finish Reason
        usage:
          $ref: '#/components/schemas/Usage'
        timing:
          $ref: '#/components/schemas/Timing'
        latents:
          anyOf:
          - items:
              $ref: '#/components/schemas/Latent'
            type: array
          - type: 'null'
          title: Latents
      type: object
      required:
      - id
      - planner
      - checkpoint
      - mode
      - trace
      - steps
      - actions
      - invalid_actions
      - finish_reason
      - usage
      - timing
      title: PlanResponse
    PlannerInfo:
      properties:
        name:
          type: string
          title: Name
        kind:
          type: string
          title: Kind
        checkpoint:
          type: string
          title: Checkpoint
        base_model:
          anyOf:
          - type: string
          - type: 'null'
          title: Base Model
        adapter:
          anyOf:
          - type: string
          - type: 'null'
          title: Adapter
        num_latent_tokens:
          anyOf:
          - type: integer
          - type: 'null'
          title: Num Latent Tokens
        prompt_style:
          anyOf:
          - type: string
          - type: 'null'
          title: Prompt Style
        prompt_template:
          anyOf:
          - type: string
          - type: 'null'
          title: Prompt Template
        hash:
          type: string
          title: Hash
      type: object
      required:
      - name
      - kind
      - checkpoint
      - hash
      title: PlannerInfo
    PlannersResponse:
      properties:
        planners:
          items:
            $ref: '#/components/schemas/PlannerInfo'
          type: array
          title: Planners
        default:
          type: string
          title: Default
      type: object
      required:
      - planners
      - default
      title: PlannersResponse
    ReadyResponse:
      properties:
        ready:
          type: boolean
          title: Ready
        planners:
          items:
            type: string
          type: array
          title: Planners
        in_flight:
          additionalProperties:
            type: integer
          type: object
          title: In Flight
          default: {}
      type: object
      required:
      - ready
      - planners
      title: ReadyResponse
    SceneObject:
      properties:
        name:
          type: string
          maxLength: 64
          minLength: 1
          pattern: ^[A-Za-z][A-Za-z0-9_]*$
          title: Name
        point:
          prefixItems:
          - type: number
            maximum: 1000.0
            minimum: 0.0
          - type: number
            maximum: 1000.0
            minimum: 0.0
          type: array
          maxItems: 2
          minItems: 2
          title: Point
      additionalProperties: false
      type: object
      required:
      - name
      - point
      title: SceneObject
      description: A detected object and the image position of its centre, normalised
        to 0-1000 on both axes.
    StreamOptions:
      properties:
        include_usage:
          type: boolean
          title: Include Usage
          default: false
      type: object
      title: StreamOptions
    Timing:
      properties:
        queue_ms:
          type: number
          title: Queue Ms
          default: 0.0
        preprocess_ms:
          type: number
          title: Preprocess Ms
          default: 0.0
        prefill_ms:
          type: number
          title: Prefill Ms
          default: 0.0
        decode_ms:
          type: number
          title: Decode Ms
          default: 0.0
        total_ms:
          type: number
          title: Total Ms
          default: 0.0
      type: object
      title: Timing
    TraceStep:
      properties:
        index:
          type: integer
          title: Index
        text:
          type: string
          title: Text
        visual_thought:
          type: boolean
          title: Visual Thought
      type: object
      required:
      - index
      - text
      - visual_thought
      title: TraceStep
      description: One `Step k:` of the reasoning trace, its text with visual-thought
        spans removed.
    Usage:
      properties:
        prompt_tokens:
          type: integer
          title: Prompt Tokens
          default: 0
        image_tokens:
          type: integer
          title: Image Tokens
          default: 0
        reasoning_tokens:
          type: integer
          title: Reasoning Tokens
          default: 0
        visual_thought_tokens:
          type: integer
          title: Visual Thought Tokens
          default: 0
        visual_thoughts:
          type: integer
          title: Visual Thoughts
          default: 0
        oracle_visual_thoughts:
          type: integer
          title: Oracle Visual Thoughts
          default: 0
        answer_tokens:
          type: integer
          title: Answer Tokens
          default: 0
        completion_tokens:
          type: integer
          title: Completion Tokens
          default: 0
      type: object
      title: Usage
    VersionResponse:
      properties:
        schema_version:
          type: string
          title: Schema Version
        python:
          type: string
          title: Python
        packages:
          additionalProperties:
            anyOf:
            - type: string
            - type: 'null'
          type: object
          title: Packages
        device:
          type: string
          title: Device
      type: object
      required:
      - schema_version
      - python
      - packages
      - device
      title: VersionResponse
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: The server's API key (--api-key).
security:
- bearer: []
- {}
