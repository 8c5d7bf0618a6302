openapi: 3.1.0
info:
  title: meshtex
  summary: Text-to-texture for existing 3D meshes
  description: 'Every error is application/problem+json with a stable `code`.


    Limits (settings, `MESHTEX_*`; the values of this server):

    - upload: at most 104857600 bytes (413 file_too_large)

    - faces: at most 500000 after placing every node (413 too_many_faces)

    - placed primitives: at most 20000 (413 too_many_parts)

    - materials of a mesh: at most 256 (413 too_many_materials)

    - decoded image pixels: at most 67108864 per texture or mask (413 image_too_large)

    - queued or running jobs per key: 4 (429 too_many_active_jobs)

    - uploads read at once: 4 per key, 8 per client address (429 too_many_uploads)

    - kept per key: 10000 job records, 21474836480 bytes in the store (429 quota_exceeded)

    - a job''s memory, estimated from its params and its mesh''s materials, must fit
    a worker''s budget (422 over_memory_budget)

    - requests a minute per key on POST /v1/jobs: 60 (429 rate_limited)

    - a job runs at most 3600 s and its record is kept 604800 s

    - event streams: 1000 open, 100 per key (503 too_many_streams); each ends after
    600 s (reconnect with Last-Event-ID)'
  version: 0.1.0
paths:
  /v1/jobs:
    post:
      summary: 'Submit a job (multipart: file + params JSON)'
      operationId: create_job_v1_jobs_post
      security:
      - bearer: []
      - apiKey: []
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
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPublic'
          links:
            GetJob:
              operationId: get_job_v1_jobs__job_id__get
              parameters:
                job_id: $response.body#/id
            CancelJob:
              operationId: cancel_job_v1_jobs__job_id__cancel_post
              parameters:
                job_id: $response.body#/id
            DeleteJob:
              operationId: delete_job_v1_jobs__job_id__delete
              parameters:
                job_id: $response.body#/id
            JobEvents:
              operationId: job_events_v1_jobs__job_id__events_get
              parameters:
                job_id: $response.body#/id
          headers:
            Location:
              schema:
                type: string
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: 'upload_stalled: no byte of the body came for MESHTEX_BODY_IDLE_S
            seconds'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: 'the upload is over a limit: bytes, faces, placed parts or
            image pixels'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: the file is not a mesh this service reads, or the mask not
            a PNG or JPEG
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: 'the params, file or webhook cannot be used; among the codes
            that depend on the file or the server rather than on this schema: unknown_material
            and empty_selection (materials names what the file lacks; the problem''s
            materials member lists what it has), too_many_variants (more looks than
            the server''s MESHTEX_MAX_VARIANTS), duplicate_variant_names (two looks''
            names equal regardless of case), over_memory_budget (the job''s memory,
            estimated from its params and the mesh''s materials, fits no worker''s
            MESHTEX_MEMORY_BUDGET; the detail gives the estimate), reference_missing,
            reference_unnamed and reference_duplicate (the reference parts and params.references
            do not match by file name), reference_unreadable and reference_empty (an
            image that cannot be read, or shows no subject), idempotency_key_reused'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate limit, active-job cap, uploads in flight or in validation
            (see Retry-After), or quota_exceeded (the key keeps all the job records
            or stored bytes it may)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              description: Other text parts are ignored; one file part only, `file`
                or `mask` (400 bad_upload otherwise), and for a texture job up to
                6 `reference` parts, each the image of one entry of `params.references`
                by its file name. `params` may come as a text part or as a file part
                of JSON (as Swagger UI and requests' files= send it).
              required:
              - params
              properties:
                kind:
                  type: string
                  enum:
                  - texture
                  - images
                  default: texture
                params:
                  description: 'JSON: TextureJobParams (kind texture) or ImagesJobParams'
                  anyOf:
                  - $ref: '#/components/schemas/TextureJobParams'
                  - $ref: '#/components/schemas/ImagesJobParams'
                file:
                  type: string
                  format: binary
                  description: 'texture: the mesh (OBJ, a .zip bundle, GLB or glTF,
                    PLY, STL, OFF), within the server''s limits on bytes, faces, parts
                    and image pixels'
                mask:
                  type: string
                  format: binary
                  description: 'images: an optional PNG or JPEG mask of at least 8
                    x 8 pixels (white is the shared region), within the image pixel
                    limit'
                reference:
                  type: array
                  maxItems: 6
                  items:
                    type: string
                    format: binary
                  description: 'texture: concept art, a PNG, JPEG or WebP of at most
                    4096 px a side each, with or without alpha, on a plain or transparent
                    background; its file name is the `image` of its entry in `params.references`
                    (422 reference_missing for an entry without one, reference_empty
                    for an image without a subject)'
                webhook_url:
                  type: string
                  default: ''
                  format: uri
                  pattern: ^https?://
                  maxLength: 2048
                  description: an http(s) URL whose host resolves only to public addresses
                    (or is on the server's allow list); 422 webhook_url_forbidden
                    otherwise
                webhook_events:
                  type: string
                  pattern: ^(status|stage|progress|log|terminal)(,(status|stage|progress|log|terminal))*$
                  default: terminal
                  description: 'comma-separated: status,stage,progress,log,terminal'
              oneOf:
              - properties:
                  kind:
                    const: texture
                  params:
                    $ref: '#/components/schemas/TextureJobParams'
                  mask: false
                required:
                - file
              - properties:
                  kind:
                    const: images
                  params:
                    $ref: '#/components/schemas/ImagesJobParams'
                  file: false
                  reference: false
                required:
                - kind
            encoding:
              params:
                contentType: application/json
              file:
                contentType: model/gltf-binary, model/gltf+json, model/obj, model/stl,
                  model/x-ply, model/x-off, application/zip
              mask:
                contentType: image/png, image/jpeg
    get:
      summary: The caller's jobs, newest first
      operationId: list_jobs_v1_jobs_get
      security:
      - bearer: []
      - apiKey: []
      parameters:
      - name: status
        in: query
        required: false
        schema:
          anyOf:
          - enum:
            - queued
            - running
            - succeeded
            - failed
            - canceled
            type: string
          - type: 'null'
          description: only the jobs with this status
          title: Status
        description: only the jobs with this status
      - name: cursor
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: next_cursor of the page before
          pattern: ^[0-9]{1,20}(\.[0-9]{1,20})?(e[+-]?[0-9]{1,2})?:[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$
          title: Cursor
        description: next_cursor of the page before
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 100
          minimum: 1
          default: 20
          title: Limit
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobList'
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}:
    get:
      summary: One job
      operationId: get_job_v1_jobs__job_id__get
      security:
      - bearer: []
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          description: the job's id (a UUID)
          format: uuid
          title: Job Id
        description: the job's id (a UUID)
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPublic'
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
    delete:
      summary: Delete a job's record and artifacts
      operationId: delete_job_v1_jobs__job_id__delete
      security:
      - bearer: []
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          description: the job's id (a UUID)
          format: uuid
          title: Job Id
        description: the job's id (a UUID)
      responses:
        '204':
          description: Successful Response
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/cancel:
    post:
      summary: Cancel a job
      operationId: cancel_job_v1_jobs__job_id__cancel_post
      security:
      - bearer: []
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          description: the job's id (a UUID)
          format: uuid
          title: Job Id
        description: the job's id (a UUID)
      responses:
        '200':
          description: 'the job has ended: canceled before it ran, or already finished
            (a no-op)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPublic'
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '202':
          description: 'the job is running: the cancel is requested (cancel_requested
            true) and the job ends canceled at its next step'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPublic'
  /v1/inspect:
    post:
      summary: What a mesh file holds (its materials), read under the upload limits;
        no job is made
      operationId: inspect_mesh_v1_inspect_post
      requestBody:
        content:
          multipart/form-data:
            schema:
              properties:
                file:
                  type: string
                  format: binary
                  description: a mesh, as POST /v1/jobs takes it, within the same
                    limits
              type: object
              required:
              - file
            encoding:
              file:
                contentType: model/gltf-binary, model/gltf+json, model/obj, model/stl,
                  model/x-ply, model/x-off, application/zip
        required: true
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/MeshInspection'
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: not a multipart body, or a form this operation does not take
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: 'upload_stalled: no byte of the body came for MESHTEX_BODY_IDLE_S
            seconds'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: 'the upload is over a limit: bytes, faces or placed parts'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: the file is not a mesh this service reads
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: the file cannot be read as a mesh
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: rate limit, uploads in flight or in validation; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - bearer: []
      - apiKey: []
  /v1/jobs/{job_id}/artifacts/{name}:
    head:
      summary: 'An artifact''s size, ETag and type: the headers of its GET, no body'
      operationId: head_artifact_v1_jobs__job_id__artifacts__name__head
      security:
      - bearer: []
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          description: the job's id (a UUID)
          format: uuid
          title: Job Id
        description: the job's id (a UUID)
      - name: name
        in: path
        required: true
        schema:
          type: string
          description: 'an artifact''s name: grid.png, manifest.json, metrics.json,
            model.glb, model.usdz, model.zip, preview.png, reference_overlap.png,
            references.png, texture.png, views.png, or texture_<variant>.png'
          pattern: ^(model\.glb|model\.zip|model\.usdz|texture\.png|preview\.png|views\.png|references\.png|reference_overlap\.png|grid\.png|metrics\.json|manifest\.json|texture_[A-Za-z0-9][A-Za-z0-9_-]{0,63}\.png)$
          title: Name
        description: 'an artifact''s name: grid.png, manifest.json, metrics.json,
          model.glb, model.usdz, model.zip, preview.png, reference_overlap.png, references.png,
          texture.png, views.png, or texture_<variant>.png'
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
    get:
      summary: Download an artifact (ETag, Range, or a redirect)
      operationId: get_artifact_v1_jobs__job_id__artifacts__name__get
      security:
      - bearer: []
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          description: the job's id (a UUID)
          format: uuid
          title: Job Id
        description: the job's id (a UUID)
      - name: name
        in: path
        required: true
        schema:
          type: string
          description: 'an artifact''s name: grid.png, manifest.json, metrics.json,
            model.glb, model.usdz, model.zip, preview.png, reference_overlap.png,
            references.png, texture.png, views.png, or texture_<variant>.png'
          pattern: ^(model\.glb|model\.zip|model\.usdz|texture\.png|preview\.png|views\.png|references\.png|reference_overlap\.png|grid\.png|metrics\.json|manifest\.json|texture_[A-Za-z0-9][A-Za-z0-9_-]{0,63}\.png)$
          title: Name
        description: 'an artifact''s name: grid.png, manifest.json, metrics.json,
          model.glb, model.usdz, model.zip, preview.png, reference_overlap.png, references.png,
          texture.png, views.png, or texture_<variant>.png'
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/events:
    get:
      summary: Server-Sent Events of a job (resumable with Last-Event-ID)
      operationId: job_events_v1_jobs__job_id__events_get
      security:
      - bearer: []
      - apiKey: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          description: the job's id (a UUID)
          format: uuid
          title: Job Id
        description: the job's id (a UUID)
      - name: Last-Event-ID
        in: header
        required: false
        description: resume after this event id (EventSource sends it on reconnect)
        schema:
          type: string
          pattern: ^[0-9]{1,19}(-[0-9]{1,19})?$
      - name: last_event_id
        in: query
        required: false
        description: the same, for clients that cannot set headers
        schema:
          type: string
          pattern: ^[0-9]{1,19}(-[0-9]{1,19})?$
      responses:
        '200':
          description: Successful Response
          content:
            text/event-stream:
              schema:
                description: 'one event: a JobPublic-shaped job in data for terminal,
                  its change for the others'
                type: object
                required:
                - data
                properties:
                  id:
                    type: string
                    pattern: ^[0-9]{1,19}(-[0-9]{1,19})?$
                  event:
                    type: string
                    enum:
                    - status
                    - stage
                    - progress
                    - log
                    - terminal
                  data:
                    type: string
                    contentMediaType: application/json
                  retry:
                    type: integer
                    minimum: 0
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/models:
    get:
      summary: Backends and whether a live worker can run each
      operationId: list_models_v1_models_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelList'
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - bearer: []
      - apiKey: []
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
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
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
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: 'not ready: checks says what is missing'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /metrics:
    get:
      summary: Prometheus metrics
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Successful Response
        4XX:
          description: problem+json with a stable code
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Redis or the object store is unavailable; see Retry-After
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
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
          format: uuid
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
          anyOf:
          - $ref: '#/components/schemas/TextureJobParams'
          - $ref: '#/components/schemas/ImagesJobParams'
          additionalProperties: true
          type: object
          title: Params
          description: 'the job''s parameters as accepted: TextureJobParams (kind
            texture) or ImagesJobParams'
        input_name:
          anyOf:
          - type: string
          - type: 'null'
          title: Input Name
        warnings:
          items:
            $ref: '#/components/schemas/JobWarning'
          type: array
          title: Warnings
          description: what the owner should know about the request
          default: []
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
        step:
          anyOf:
          - type: string
            enum:
            - prep
            - gpu
          - type: 'null'
          title: Step
          description: 'With a preparation queue (MESHTEX_PREP_QUEUE_NAME): the texture
            job''s step, ''prep'' (load, validate, UVs, on a CPU host) or ''gpu''
            (the model work and the bake); null when it runs in one go'
        prep_attempts:
          anyOf:
          - type: integer
          - type: 'null'
          title: Prep Attempts
          description: Claims of the preparation step (after it handed on)
        webhook_url:
          anyOf:
          - type: string
          - type: 'null'
          title: Webhook Url
        cancel_requested:
          type: boolean
          title: Cancel Requested
          description: a cancel was asked for; a running job ends canceled at its
            next step
          default: false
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
    JobWarning:
      properties:
        code:
          type: string
          title: Code
          description: 'stable: texture_size_beyond_views'
        message:
          type: string
          title: Message
        texture_size:
          anyOf:
          - type: integer
          - type: 'null'
          title: Texture Size
        suggested_texture_size:
          anyOf:
          - type: integer
          - type: 'null'
          title: Suggested Texture Size
        texels_per_pixel:
          anyOf:
          - type: number
          - type: 'null'
          title: Texels Per Pixel
        bake_and_export_seconds:
          anyOf:
          - type: number
          - type: 'null'
          title: Bake And Export Seconds
          description: estimated, at the model's measured rates
        suggested_bake_and_export_seconds:
          anyOf:
          - type: number
          - type: 'null'
          title: Suggested Bake And Export Seconds
        bake_bytes:
          anyOf:
          - type: integer
          - type: 'null'
          title: Bake Bytes
          description: the bake's memory, typically (estimated)
      type: object
      required:
      - code
      - message
      title: JobWarning
      description: Something about an accepted job that its owner should know before
        it runs (it still runs).
    MaterialInfo:
      properties:
        index:
          type: integer
          title: Index
          description: the material's place in the file (an OBJ's usemtl slot, a glTF
            material)
        name:
          type: string
          title: Name
          description: its name in the file, as the materials parameter takes it
      type: object
      required:
      - index
      - name
      title: MaterialInfo
    MeshInspection:
      properties:
        input_name:
          anyOf:
          - type: string
          - type: 'null'
          title: Input Name
        size_bytes:
          type: integer
          title: Size Bytes
        materials:
          anyOf:
          - items:
              $ref: '#/components/schemas/MaterialInfo'
            type: array
          - type: 'null'
          title: Materials
          description: 'the file''s materials, in its order (null: the reader could
            not list them)'
      type: object
      required:
      - size_bytes
      - materials
      title: MeshInspection
      description: What an uploaded mesh holds, for a form to offer before it submits.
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
        description:
          type: string
          title: Description
          description: what the backend is, and what it is for
          default: ''
        capabilities:
          items:
            type: string
          type: array
          title: Capabilities
          description: 'the jobs it runs: texture (a mesh, Alg. 3), images (Alg. 1,
            no mesh)'
          default: []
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
    Reference:
      additionalProperties: false
      description: 'One concept-art image tied to a view: ``view`` (front, back, left,
        right, top, bottom, or

        "az,el" in degrees), ``image`` (the file: the name of the upload''s ``reference``
        part, or a path for

        the CLI), and the look it belongs to (unset: every look).'
      properties:
        view:
          description: front, back, left, right, top, bottom, or 'az,el' degrees
          maxLength: 40
          title: View
          type: string
        image:
          description: 'the image: its upload part''s file name'
          maxLength: 255
          minLength: 1
          title: Image
          type: string
        look:
          anyOf:
          - pattern: ^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$
            type: string
          - type: 'null'
          default: null
          description: 'the look it is for; unset: all'
          title: Look
      required:
      - view
      - image
      title: Reference
      type: object
    Variant:
      additionalProperties: false
      description: 'One look of a job with variants: its name (the glTF variant, the
        USD variant, the file names),

        prompt, and optionally its own negative prompt and seed (unset: the job''s).'
      properties:
        name:
          description: the look's name (letters, digits, '_' and '-', 1-64, starting
            with a letter or digit), distinct in the job regardless of case
          pattern: ^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$
          title: Name
          type: string
        prompt:
          description: what this look's texture should show
          maxLength: 1000
          minLength: 1
          pattern: \S
          title: Prompt
          type: string
        negative_prompt:
          anyOf:
          - maxLength: 1000
            type: string
          - type: 'null'
          default: null
          description: 'unset: the job''s negative prompt'
          title: Negative Prompt
        seed:
          anyOf:
          - maximum: 9223372036854775807
            minimum: 0
            type: integer
          - type: 'null'
          default: null
          description: 'unset: the job''s seed'
          title: Seed
      required:
      - name
      - prompt
      title: Variant
      type: object
    TextureJobParams:
      additionalProperties: false
      anyOf:
      - properties:
          prompt:
            type: string
        required:
        - prompt
      - properties:
          variants:
            type: array
        required:
        - variants
      description: 'The engine''s texturing parameters (declared once, in engine.params)
        and the model to run, checked

        as the engine checks them, presets filled and the backend''s rules kept, before
        a job is queued.'
      if:
        properties:
          camera_layout:
            const: list
        required:
        - camera_layout
      properties:
        prompt:
          anyOf:
          - maxLength: 1000
            minLength: 1
            pattern: \S
            type: string
          - type: 'null'
          default: null
          description: what the texture should show (needed unless variants are given;
            beside variants it is the first look, named 'default')
          title: Prompt
        negative_prompt:
          default: ''
          description: what the result should not show
          maxLength: 1000
          title: Negative Prompt
          type: string
        variants:
          anyOf:
          - items:
              $ref: '#/components/schemas/Variant'
            maxItems: 16
            minItems: 1
            type: array
          - type: 'null'
          default: null
          description: 'several looks in one job: the geometry work runs once, the
            glb holds them as KHR_materials_variants (the first is the default), the
            usdz as a variant set ''texture'', the zip one MTL and the png one texture
            per look'
          title: Variants
        variant_alpha:
          default: 0.0
          description: 'how strongly the looks share their layout: at each denoising
            step every look''s latent texture moves this share of the way to the looks''
            mean (Alg. 1''s joint update; 0: independent looks, the same as separate
            jobs with their seeds; 0.03 is Alg. 1''s alpha 0.97); a value over 0 also
            starts every look from the first look''s noise'
          maximum: 0.97
          minimum: 0.0
          title: Variant Alpha
          type: number
        references:
          anyOf:
          - items:
              $ref: '#/components/schemas/Reference'
            maxItems: 6
            minItems: 1
            type: array
          - type: 'null'
          default: null
          description: 'concept art for named views: each image is aligned to the
            mesh''s silhouette from its view, held in the denoising loop so that the
            other views agree with it, and baked where it sees the surface; the prompt
            paints the rest'
          title: References
        reference_min_iou:
          default: 0.85
          description: the least overlap (IoU) of a reference's subject with the mesh's
            silhouette after alignment; below it the job fails reference_misaligned
            instead of painting the image onto the wrong place
          maximum: 1.0
          minimum: 0.0
          title: Reference Min Iou
          type: number
        materials:
          anyOf:
          - items:
              anyOf:
              - maxLength: 256
                minLength: 1
                type: string
              - minimum: 0
                type: integer
            maxItems: 256
            minItems: 1
            type: array
          - type: 'null'
          default: null
          description: texture only these materials (glTF material names or indices,
            OBJ usemtl names); the others come back as they went in and are shown
            to the model as known pixels
          title: Materials
          uniqueItems: true
        quality:
          anyOf:
          - enum:
            - draft
            - standard
            - high
            type: string
          - type: 'null'
          default: null
          description: 'preset for steps, views, resolution, invert_steps, texture_size,
            latent_texture_size and fill_views; unset: standard (a server: its default,
            draft where it runs the tiny model)'
          title: Quality
        seed:
          default: 0
          description: 'the seed of every random draw: the same inputs and seed give
            the same texture'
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
          description: 'denoising steps; unset: from the quality preset (draft 20,
            standard 50, high 75), and a value given here wins'
          title: Steps
        guidance_scale:
          default: 7.5
          description: classifier-free guidance
          maximum: 50.0
          minimum: 0.0
          title: Guidance Scale
          type: number
        scheduler:
          default: ddim
          description: the diffusion scheduler
          enum:
          - ddim
          - euler
          - dpmsolver++
          - unipc
          title: Scheduler
          type: string
        eta:
          default: 0.0
          description: DDIM eta (its noise is drawn in texture space)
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
          description: 'views around the mesh; unset: from the quality preset (draft
            6, standard 8, high 16), and a value given here wins'
          title: Views
        camera_layout:
          default: sphere
          description: where the cameras are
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
              - maximum: 90.0
                minimum: -90.0
                type: number
              type: array
            maxItems: 32
            minItems: 1
            type: array
          - type: 'null'
          default: null
          description: (azimuth, elevation) degrees of each view, for camera_layout
            list (and only there)
          title: Angles
        front_weight:
          default: 1.0
          description: weight of the front view in the texture update
          maximum: 10.0
          minimum: 0.1
          title: Front Weight
          type: number
        view_prompts:
          default: true
          description: append ', front view', ', back view' etc. to the prompt
          title: View Prompts
          type: boolean
        sh_order:
          default: 1
          description: spherical-harmonic order of the latent texture
          enum:
          - 0
          - 1
          - 2
          title: Sh Order
          type: integer
        alpha:
          default: 0.9
          description: how strongly the views are pulled to the latent texture at
            each step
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
          description: 'side of the latent texture, or auto; unset: from the quality
            preset (draft 128, standard auto, high 196), and a value given here wins'
          title: Latent Texture Size
        weight_power:
          default: 1.0
          description: exponent of the view-angle weights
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
          description: 'side of each view in pixels; unset: from the quality preset
            (draft 256, standard 512, high 512), and a value given here wins'
          title: Resolution
        texture_size:
          anyOf:
          - maximum: 4096
            minimum: 512
            type: integer
          - type: 'null'
          default: null
          description: 'side of the baked texture in pixels; unset: from the quality
            preset (draft 512, standard 1024, high 2048), and a value given here wins'
          title: Texture Size
        uv:
          default: auto
          description: keep the mesh's UVs, unwrap new ones, or auto (keep when usable)
          enum:
          - auto
          - keep
          - unwrap
          title: Uv
          type: string
        background:
          default: noise
          description: the background behind the mesh
          enum:
          - noise
          - fixed
          title: Background
          type: string
        invert:
          default: true
          description: GAN inversion of the views into the latent texture
          title: Invert
          type: boolean
        invert_steps:
          anyOf:
          - maximum: 500
            minimum: 0
            type: integer
          - type: 'null'
          default: null
          description: 'steps of the inversion; unset: from the quality preset (draft
            10, standard 40, high 80), and a value given here wins'
          title: Invert Steps
        invert_lr:
          default: 0.02
          description: learning rate of the inversion
          maximum: 1.0
          minimum: 1.0e-05
          title: Invert Lr
          type: number
        invert_tol:
          default: 0.001
          description: the inversion stops when its loss improves by less than this
          maximum: 1.0
          minimum: 0.0
          title: Invert Tol
          type: number
        invert_texture_size:
          default: 512
          description: side of the texture the inversion fits
          maximum: 2048
          minimum: 64
          title: Invert Texture Size
          type: integer
        fill_views:
          anyOf:
          - const: auto
            type: string
          - maximum: 32
            minimum: 0
            type: integer
          - type: 'null'
          default: null
          description: 'the most extra views that paint what the job''s views missed
            but some exterior camera sees (0: none; auto: as many as the job has views),
            picked greedily after the main pass; unset: from the quality preset (draft
            0, standard auto, high auto), and a value given here wins'
          title: Fill Views
        fill_target:
          default: 0.99
          description: fill views are added until this share of the exterior-visible
            texels is seen (or fill_views)
          maximum: 1.0
          minimum: 0.5
          title: Fill Target
          type: number
        fill_mode:
          default: joint
          description: 'joint: one MultiDiffusion over all fill views; sequential:
            one fill view at a time, each seeing what the previous ones painted'
          enum:
          - joint
          - sequential
          title: Fill Mode
          type: string
        fill_invert:
          default: true
          description: the fill views' latents pulled by the GAN inversion to agree
            with the main views (held fixed) and with each other where they paint
            (with invert)
          title: Fill Invert
          type: boolean
        fill_candidates:
          default: 64
          description: candidate directions over the whole sphere for visibility and
            fill views
          maximum: 256
          minimum: 8
          title: Fill Candidates
          type: integer
        view_chunk:
          anyOf:
          - const: auto
            type: string
          - maximum: 32
            minimum: 1
            type: integer
          default: auto
          description: 'views per batched op (UNet, decode, inversion backward, spread):
            auto sizes it from the worker''s memory budget and one view''s cost, measured
            on the first chunk; it changes memory and speed, not the result'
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
          uniqueItems: true
        model:
          default: auto
          description: 'the backend (GET /v1/models); auto: the server''s MESHTEX_DEFAULT_MODEL,
            else the first that its workers run of sd2-depth, tiny'
          enum:
          - auto
          - sd2-depth
          - tiny
          - oracle
          title: Model
          type: string
      then:
        properties:
          angles:
            minItems: 1
            type: array
        required:
        - angles
      title: TextureJobParams
      type: object
    ImagesJobParams:
      additionalProperties: false
      description: 'Consistent 2D diffusion (Alg. 1): N prompts, a centred shared
        square (half the resolution when

        ``center_crop`` is unset) or an uploaded mask; checked as the engine checks
        them.'
      properties:
        prompts:
          description: one prompt per image
          items:
            maxLength: 1000
            minLength: 1
            pattern: \S
            type: string
          maxItems: 16
          minItems: 1
          title: Prompts
          type: array
        negative_prompt:
          default: ''
          description: what the result should not show
          maxLength: 1000
          title: Negative Prompt
          type: string
        alpha:
          default: 0.97
          description: how strongly the shared region agrees
          maximum: 1.0
          minimum: 0.0
          title: Alpha
          type: number
        seed:
          default: 0
          description: the seed of every random draw
          maximum: 9223372036854775807
          minimum: 0
          title: Seed
          type: integer
        steps:
          default: 50
          description: denoising steps
          maximum: 200
          minimum: 1
          title: Steps
          type: integer
        guidance_scale:
          default: 7.5
          description: classifier-free guidance
          maximum: 50.0
          minimum: 0.0
          title: Guidance Scale
          type: number
        resolution:
          default: 512
          description: side of each image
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
          description: 'side of the centred shared square in pixels (a side over resolution
            shares the whole image); unset: half the resolution, or the mask'
          title: Center Crop
        model:
          default: auto
          description: 'the backend, one with the images capability; auto: the server''s
            MESHTEX_DEFAULT_MODEL, else the first that its workers run of sd2-depth,
            tiny'
          enum:
          - auto
          - sd2-depth
          - tiny
          title: Model
          type: string
      required:
      - prompts
      title: ImagesJobParams
      type: object
    Problem:
      description: RFC 9457 problem details; ``code`` is stable and names the problem.
      properties:
        type:
          title: Type
          type: string
        title:
          title: Title
          type: string
        status:
          title: Status
          type: integer
        detail:
          title: Detail
          type: string
        code:
          title: Code
          type: string
        instance:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Instance
        errors:
          anyOf:
          - items:
              additionalProperties: true
              type: object
            type: array
          - type: 'null'
          default: null
          title: Errors
        materials:
          anyOf:
          - items:
              additionalProperties: true
              type: object
            type: array
          - type: 'null'
          default: null
          description: 'unknown_material and empty_selection: the materials the file
            has, {index, name}'
          title: Materials
      required:
      - type
      - title
      - status
      - detail
      - code
      title: Problem
      type: object
  securitySchemes:
    bearer:
      type: http
      description: an API key as a bearer token
      scheme: bearer
    apiKey:
      type: apiKey
      in: header
      name: X-API-Key
