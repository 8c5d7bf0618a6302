openapi: 3.1.0
info:
  title: meshtex
  summary: Text-to-texture for existing 3D meshes
  version: 0.1.0
paths:
  /v1/jobs:
    post:
      summary: 'Submit a job (multipart: file + params JSON)'
      operationId: create_job_v1_jobs_post
      parameters:
      - name: idempotency-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          title: Idempotency-Key
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPublic'
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required:
              - params
              properties:
                file:
                  type: string
                  format: binary
                  description: mesh or .zip bundle
                params:
                  type: string
                  description: 'JSON: TextureJobParams or ImagesJobParams'
                kind:
                  type: string
                  enum:
                  - texture
                  - images
                  default: texture
                webhook_url:
                  type: string
                webhook_events:
                  type: string
                  description: 'comma-separated: status,stage,progress,log,terminal'
    get:
      summary: The caller's jobs, newest first
      operationId: list_jobs_v1_jobs_get
      parameters:
      - name: status
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          description: 'filter: queued | running | succeeded | failed | canceled'
          title: Status
        description: 'filter: queued | running | succeeded | failed | canceled'
      - name: cursor
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          title: Cursor
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 100
          minimum: 1
          default: 20
          title: Limit
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobList'
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /v1/jobs/{job_id}:
    get:
      summary: One job
      operationId: get_job_v1_jobs__job_id__get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPublic'
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
    delete:
      summary: Delete a job's record and artifacts
      operationId: delete_job_v1_jobs__job_id__delete
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '204':
          description: Successful Response
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /v1/jobs/{job_id}/cancel:
    post:
      summary: Cancel a job
      operationId: cancel_job_v1_jobs__job_id__cancel_post
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPublic'
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /v1/jobs/{job_id}/artifacts/{name}:
    get:
      summary: Download an artifact (ETag, Range, or a redirect)
      operationId: get_artifact_v1_jobs__job_id__artifacts__name__get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /v1/jobs/{job_id}/events:
    get:
      summary: Server-Sent Events of a job (resumable with Last-Event-ID)
      operationId: job_events_v1_jobs__job_id__events_get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: last-event-id
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Last-Event-Id
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '200':
          description: Successful Response
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /v1/models:
    get:
      summary: Backends and whether a live worker can run each
      operationId: list_models_v1_models_get
      parameters:
      - name: authorization
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Authorization
      - name: x-api-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: X-Api-Key
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelList'
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /healthz:
    get:
      summary: The process is up
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /readyz:
    get:
      summary: Redis, storage and a live worker with its model
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
  /metrics:
    get:
      summary: Prometheus metrics
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Successful Response
        4XX:
          description: problem+json
          content:
            application/problem+json: {}
components:
  schemas:
    Health:
      properties:
        status:
          type: string
          title: Status
        checks:
          additionalProperties:
            type: string
          type: object
          title: Checks
          default: {}
      type: object
      required:
      - status
      title: Health
    JobErrorInfo:
      properties:
        code:
          type: string
          title: Code
        message:
          type: string
          title: Message
      type: object
      required:
      - code
      - message
      title: JobErrorInfo
    JobList:
      properties:
        items:
          items:
            $ref: '#/components/schemas/JobPublic'
          type: array
          title: Items
        next_cursor:
          anyOf:
          - type: string
          - type: 'null'
          title: Next Cursor
      type: object
      required:
      - items
      title: JobList
    JobPublic:
      properties:
        id:
          type: string
          title: Id
        kind:
          type: string
          enum:
          - texture
          - images
          title: Kind
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - canceled
          title: Status
        queue_position:
          anyOf:
          - type: integer
          - type: 'null'
          title: Queue Position
        progress:
          $ref: '#/components/schemas/Progress'
          default:
            step: 0
            total: 0
            fraction: 0.0
        created_at:
          type: string
          format: date-time
          title: Created At
        started_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Started At
        finished_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Finished At
        params:
          additionalProperties: true
          type: object
          title: Params
        input_name:
          anyOf:
          - type: string
          - type: 'null'
          title: Input Name
        error:
          anyOf:
          - $ref: '#/components/schemas/JobErrorInfo'
          - type: 'null'
        artifacts:
          additionalProperties:
            type: string
          type: object
          title: Artifacts
          default: {}
        metrics:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Metrics
        attempts:
          type: integer
          title: Attempts
          default: 0
        webhook_url:
          anyOf:
          - type: string
          - type: 'null'
          title: Webhook Url
        links:
          additionalProperties:
            type: string
          type: object
          title: Links
          default: {}
      type: object
      required:
      - id
      - kind
      - status
      - created_at
      - params
      title: JobPublic
    ModelInfo:
      properties:
        name:
          type: string
          title: Name
        available:
          type: boolean
          title: Available
        detail:
          type: string
          title: Detail
          default: ''
      type: object
      required:
      - name
      - available
      title: ModelInfo
    ModelList:
      properties:
        items:
          items:
            $ref: '#/components/schemas/ModelInfo'
          type: array
          title: Items
      type: object
      required:
      - items
      title: ModelList
    Progress:
      properties:
        stage:
          anyOf:
          - type: string
          - type: 'null'
          title: Stage
        step:
          type: integer
          title: Step
          default: 0
        total:
          type: integer
          title: Total
          default: 0
        fraction:
          type: number
          title: Fraction
          default: 0.0
        eta_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Eta S
      type: object
      title: Progress
    TextureJobParams:
      additionalProperties: false
      description: The engine's texturing parameters (bounds as the engine enforces
        them).
      properties:
        prompt:
          maxLength: 1000
          minLength: 1
          title: Prompt
          type: string
        negative_prompt:
          default: ''
          maxLength: 1000
          title: Negative Prompt
          type: string
        model:
          default: auto
          enum:
          - auto
          - sd2-depth
          - tiny
          - oracle
          title: Model
          type: string
        quality:
          anyOf:
          - enum:
            - draft
            - standard
            - high
            type: string
          - type: 'null'
          default: null
          description: 'preset for steps, views, resolution, invert_steps, texture_size
            and latent_texture_size; unset: the server''s default (standard; draft
            where it runs the tiny model)'
          title: Quality
        seed:
          default: 0
          maximum: 9223372036854775807
          minimum: 0
          title: Seed
          type: integer
        steps:
          anyOf:
          - maximum: 200
            minimum: 1
            type: integer
          - type: 'null'
          default: null
          description: 'unset: from the quality preset (draft 20, standard 50, high
            75); a value given here wins'
          title: Steps
        guidance_scale:
          default: 7.5
          maximum: 50.0
          minimum: 0.0
          title: Guidance Scale
          type: number
        scheduler:
          default: ddim
          enum:
          - ddim
          - euler
          - dpmsolver++
          - unipc
          title: Scheduler
          type: string
        eta:
          default: 0.0
          maximum: 1.0
          minimum: 0.0
          title: Eta
          type: number
        views:
          anyOf:
          - maximum: 32
            minimum: 1
            type: integer
          - type: 'null'
          default: null
          description: 'unset: from the quality preset (draft 6, standard 8, high
            16); a value given here wins'
          title: Views
        camera_layout:
          default: sphere
          enum:
          - sphere
          - hemisphere
          - ring
          - list
          title: Camera Layout
          type: string
        angles:
          anyOf:
          - items:
              maxItems: 2
              minItems: 2
              prefixItems:
              - type: number
              - type: number
              type: array
            maxItems: 32
            type: array
          - type: 'null'
          default: null
          title: Angles
        front_weight:
          default: 1.0
          maximum: 10.0
          minimum: 0.1
          title: Front Weight
          type: number
        view_prompts:
          default: true
          title: View Prompts
          type: boolean
        sh_order:
          default: 1
          enum:
          - 0
          - 1
          - 2
          title: Sh Order
          type: integer
        alpha:
          default: 0.9
          maximum: 1.0
          minimum: 0.0
          title: Alpha
          type: number
        latent_texture_size:
          anyOf:
          - const: auto
            type: string
          - maximum: 2048
            minimum: 16
            type: integer
          - type: 'null'
          default: null
          description: 'unset: from the quality preset (draft 96, standard auto, high
            196); a value given here wins'
          title: Latent Texture Size
        weight_power:
          default: 1.0
          maximum: 8.0
          minimum: 0.0
          title: Weight Power
          type: number
        resolution:
          anyOf:
          - maximum: 1024
            minimum: 64
            type: integer
          - type: 'null'
          default: null
          description: 'unset: from the quality preset (draft 256, standard 512, high
            512); a value given here wins'
          title: Resolution
        texture_size:
          anyOf:
          - maximum: 4096
            minimum: 512
            type: integer
          - type: 'null'
          default: null
          description: 'unset: from the quality preset (draft 512, standard 1024,
            high 2048); a value given here wins'
          title: Texture Size
        uv:
          default: auto
          enum:
          - auto
          - keep
          - unwrap
          title: Uv
          type: string
        background:
          default: noise
          enum:
          - noise
          - fixed
          title: Background
          type: string
        invert:
          default: true
          title: Invert
          type: boolean
        invert_steps:
          anyOf:
          - maximum: 500
            minimum: 0
            type: integer
          - type: 'null'
          default: null
          description: 'unset: from the quality preset (draft 10, standard 40, high
            80); a value given here wins'
          title: Invert Steps
        invert_lr:
          default: 0.02
          maximum: 1.0
          minimum: 1.0e-05
          title: Invert Lr
          type: number
        invert_texture_size:
          default: 512
          maximum: 2048
          minimum: 64
          title: Invert Texture Size
          type: integer
        view_chunk:
          anyOf:
          - const: auto
            type: string
          - maximum: 32
            minimum: 1
            type: integer
          default: auto
          description: 'views per batched GPU op (UNet, decode, inversion backward):
            auto sizes it from free device memory; it changes memory and speed, not
            the result'
          title: View Chunk
        outputs:
          default:
          - glb
          - zip
          - png
          description: 'formats to write: glb (model.glb), zip (model.zip: OBJ + MTL
            + PNGs), png (texture.png), usdz (model.usdz); preview.png, views.png,
            metrics.json and manifest.json are always written, and the job lists only
            what was written'
          items:
            enum:
            - glb
            - zip
            - png
            - usdz
            type: string
          maxItems: 4
          minItems: 1
          title: Outputs
          type: array
      required:
      - prompt
      title: TextureJobParams
      type: object
    ImagesJobParams:
      additionalProperties: false
      description: 'Consistent 2D diffusion (Alg. 1): N prompts, a centred shared
        square (half the resolution when

        ``center_crop`` is unset) or an uploaded mask.'
      properties:
        prompts:
          items:
            maxLength: 1000
            minLength: 1
            type: string
          maxItems: 16
          minItems: 1
          title: Prompts
          type: array
        negative_prompt:
          default: ''
          maxLength: 1000
          title: Negative Prompt
          type: string
        model:
          default: auto
          enum:
          - auto
          - sd2-depth
          - tiny
          title: Model
          type: string
        alpha:
          default: 0.97
          maximum: 1.0
          minimum: 0.0
          title: Alpha
          type: number
        seed:
          default: 0
          maximum: 9223372036854775807
          minimum: 0
          title: Seed
          type: integer
        steps:
          default: 50
          maximum: 200
          minimum: 1
          title: Steps
          type: integer
        guidance_scale:
          default: 7.5
          maximum: 50.0
          minimum: 0.0
          title: Guidance Scale
          type: number
        resolution:
          default: 512
          maximum: 1024
          minimum: 64
          title: Resolution
          type: integer
        center_crop:
          anyOf:
          - maximum: 1024
            minimum: 1
            type: integer
          - type: 'null'
          default: null
          title: Center Crop
      required:
      - prompts
      title: ImagesJobParams
      type: object
