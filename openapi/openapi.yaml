openapi: 3.1.0
info:
  title: aobake
  description: 'Bake ambient occlusion into point clouds: glTF POINTS with the AO in vertex colours. Errors are application/problem+json (RFC 9457).'
  version: 0.1.0
paths:
  /healthz:
    get:
      tags:
      - ops
      summary: The same as `/livez`.
      operationId: healthz
      responses:
        '200':
          description: Alive
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Alive'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /livez:
    get:
      tags:
      - ops
      summary: Alive (the process answers).
      operationId: livez
      responses:
        '200':
          description: Alive
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Alive'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /metrics:
    get:
      tags:
      - ops
      summary: Prometheus metrics (text exposition format).
      operationId: metrics
      responses:
        '200':
          description: Prometheus text
          content:
            text/plain; version=0.0.4:
              schema:
                type: string
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /openapi.json:
    get:
      tags:
      - ops
      summary: This document.
      operationId: openapi_json
      responses:
        '200':
          description: The OpenAPI 3.1 document
          content:
            application/json:
              schema:
                type: object
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /readyz:
    get:
      tags:
      - ops
      summary: 'Ready: a worker is up and jobs are accepted. Lists the devices and their workers.'
      operationId: readyz
      responses:
        '200':
          description: Ready
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: No worker is up, or shutting down
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
  /v1/bake:
    post:
      tags:
      - jobs
      summary: 'Bake synchronously: the same queue (and 429) as `/v1/jobs`, the asset as the response.'
      operationId: bake_sync
      parameters:
      - name: method
        in: query
        description: AO estimator (docs/estimators.md compares their error and time).
        required: false
        schema:
          $ref: '#/components/schemas/Method'
      - name: radius
        in: query
        description: Neighbourhood radius in world units (`inf` where the method allows it).
        required: false
        schema:
          type: string
        example: '0.05'
      - name: radius-scale
        in: query
        description: 'Radius as a multiple of the median nearest-neighbour spacing [default: 3 for paper].'
        required: false
        schema:
          type: number
          format: float
      - name: value
        in: query
        description: 'AO intensity in [0, 1]: brightness = 1 - value * (1 - AO).'
        required: false
        schema:
          type: number
          format: float
          default: 1.0
          maximum: 1
          minimum: 0
      - name: points
        in: query
        description: 'Points to sample from a mesh [default: 100000].'
        required: false
        schema:
          type: integer
          default: 100000
          minimum: 1
      - name: seed
        in: query
        description: Seed of the mesh sampling and of the rays.
        required: false
        schema:
          type: integer
          format: int64
          default: 0
          minimum: 0
      - name: rays
        in: query
        description: 'Rays per point for raycast [default: 64].'
        required: false
        schema:
          type: integer
          default: 64
          maximum: 65536
          minimum: 1
      - name: sectors
        in: query
        description: 'Azimuth sectors for horizon [default: 8].'
        required: false
        schema:
          type: integer
          default: 8
          maximum: 256
          minimum: 1
      - name: normals
        in: query
        description: |-
          Normals: keep the input's when it has them (auto), keep and fill missing ones (keep),
          or estimate (pca, paper).
        required: false
        schema:
          $ref: '#/components/schemas/NormalsMode'
      - name: normals-k
        in: query
        description: Neighbours per point for PCA normals.
        required: false
        schema:
          type: integer
          default: 12
          maximum: 64
          minimum: 3
      - name: effects
        in: query
        description: 'Effects, comma separated: ao (always on), bent_normals, ground, multibounce.'
        required: false
        schema:
          type: array
          items:
            $ref: '#/components/schemas/EffectName'
        style: form
        explode: false
      - name: up
        in: query
        description: |-
          Up axis for the ground effect: y (glTF's), z, or auto (the input's, e.g. USD's
          upAxis, else y).
        required: false
        schema:
          $ref: '#/components/schemas/UpChoice'
      - name: device
        in: query
        description: Where the bake runs; in the service, the kind of worker that may run the job.
        required: false
        schema:
          $ref: '#/components/schemas/DeviceChoice'
      - name: plane-band
        in: query
        description: 'paper: upper bound of the plane test, e <= r (radius) or e <= 1 world unit (literal).'
        required: false
        schema:
          $ref: '#/components/schemas/PlaneBand'
      - name: angle-max
        in: query
        description: 'paper: the angle that maps to fully open: `data` (the cloud''s largest) or degrees.'
        required: false
        schema:
          type: string
        example: data
      - name: k-smallest
        in: query
        description: 'paper: average the k smallest angles.'
        required: false
        schema:
          type: integer
          default: 1
          maximum: 16
          minimum: 1
      - name: color-depth
        in: query
        description: 'PLY output: bits per colour channel (8 reads everywhere; 16 bands less in dark tones).'
        required: false
        schema:
          $ref: '#/components/schemas/ColorDepth'
      - name: rgb-shade
        in: query
        description: 'LAS/LAZ output: also write the baked shade into RGB (the AO is its own `ao` dimension).'
        required: false
        schema:
          type: boolean
          default: false
      - name: output
        in: query
        description: |-
          The result's format (default `glb`), kept with the job: the result route answers in
          it, with its media type.
        required: false
        schema:
          type: string
          enum:
          - glb
          - gltf
          - ply
          - usda
          - usdz
          - las
          - laz
      - name: format
        in: query
        description: |-
          The model's format. Needed for an `application/octet-stream` or multipart body whose
          first bytes do not show it (OBJ and XYZ text are recognised by their first line);
          when given, it overrides the `Content-Type`.
        required: false
        schema:
          type: string
          enum:
          - glb
          - gltf
          - ply
          - obj
          - xyz
          - usd
          - usda
          - usdc
          - usdz
          - las
          - e57
          - laz
      requestBody:
        description: 'The model. Its format: the `format` query parameter when given, else the `Content-Type` when that is a model type, else (`application/octet-stream`, or the multipart part''s own type or file name) recognised from its first bytes.'
        content:
          application/e57:
            schema:
              type: string
              format: binary
          application/octet-stream:
            schema:
              type: string
              format: binary
          application/vnd.las:
            schema:
              type: string
              format: binary
          application/vnd.laszip:
            schema:
              type: string
              format: binary
          application/x-ply:
            schema:
              type: string
              format: binary
          model/gltf+json:
            schema:
              type: object
              description: A glTF JSON document, its buffers as data URIs (the service fetches nothing)
              additionalProperties: true
          model/gltf-binary:
            schema:
              type: string
              format: binary
          model/obj:
            schema:
              type: string
              format: binary
          model/vnd.usd:
            schema:
              type: string
              format: binary
          model/vnd.usda:
            schema:
              type: string
              format: binary
          model/vnd.usdc:
            schema:
              type: string
              format: binary
          model/vnd.usdz+zip:
            schema:
              type: string
              format: binary
          multipart/form-data:
            schema:
              type: object
              required:
              - file
              properties:
                file:
                  type: string
                  format: binary
          text/plain:
            schema:
              type: string
              format: binary
        required: true
      responses:
        '200':
          description: The baked asset, with the media type of the job's `output` format (`application/octet-stream` when the request's `Accept` names that and not the format's type)
          content:
            application/octet-stream:
              schema:
                type: string
                format: binary
            model/gltf-binary:
              schema:
                type: string
                format: binary
            model/gltf+json:
              schema:
                type: string
                format: binary
            application/x-ply:
              schema:
                type: string
                format: binary
            model/vnd.usda:
              schema:
                type: string
                format: binary
            model/vnd.usdz+zip:
              schema:
                type: string
                format: binary
            application/vnd.las:
              schema:
                type: string
                format: binary
            application/vnd.laszip:
              schema:
                type: string
                format: binary
        '400':
          description: Bad option
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: Missing or unknown bearer token
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: The body came too slowly
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: The job was cancelled (`DELETE /v1/jobs/{id}`) before it finished
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body or point count over the limit
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unknown format
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: The model cannot be read or is invalid
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Queue full
          headers:
            Retry-After:
              schema:
                type: integer
                format: int64
                minimum: 0
              description: Seconds
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: The worker failed
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: No worker, or shutting down
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/jobs:
    post:
      tags:
      - jobs
      summary: Submit a bake job.
      operationId: create_job
      parameters:
      - name: method
        in: query
        description: AO estimator (docs/estimators.md compares their error and time).
        required: false
        schema:
          $ref: '#/components/schemas/Method'
      - name: radius
        in: query
        description: Neighbourhood radius in world units (`inf` where the method allows it).
        required: false
        schema:
          type: string
        example: '0.05'
      - name: radius-scale
        in: query
        description: 'Radius as a multiple of the median nearest-neighbour spacing [default: 3 for paper].'
        required: false
        schema:
          type: number
          format: float
      - name: value
        in: query
        description: 'AO intensity in [0, 1]: brightness = 1 - value * (1 - AO).'
        required: false
        schema:
          type: number
          format: float
          default: 1.0
          maximum: 1
          minimum: 0
      - name: points
        in: query
        description: 'Points to sample from a mesh [default: 100000].'
        required: false
        schema:
          type: integer
          default: 100000
          minimum: 1
      - name: seed
        in: query
        description: Seed of the mesh sampling and of the rays.
        required: false
        schema:
          type: integer
          format: int64
          default: 0
          minimum: 0
      - name: rays
        in: query
        description: 'Rays per point for raycast [default: 64].'
        required: false
        schema:
          type: integer
          default: 64
          maximum: 65536
          minimum: 1
      - name: sectors
        in: query
        description: 'Azimuth sectors for horizon [default: 8].'
        required: false
        schema:
          type: integer
          default: 8
          maximum: 256
          minimum: 1
      - name: normals
        in: query
        description: |-
          Normals: keep the input's when it has them (auto), keep and fill missing ones (keep),
          or estimate (pca, paper).
        required: false
        schema:
          $ref: '#/components/schemas/NormalsMode'
      - name: normals-k
        in: query
        description: Neighbours per point for PCA normals.
        required: false
        schema:
          type: integer
          default: 12
          maximum: 64
          minimum: 3
      - name: effects
        in: query
        description: 'Effects, comma separated: ao (always on), bent_normals, ground, multibounce.'
        required: false
        schema:
          type: array
          items:
            $ref: '#/components/schemas/EffectName'
        style: form
        explode: false
      - name: up
        in: query
        description: |-
          Up axis for the ground effect: y (glTF's), z, or auto (the input's, e.g. USD's
          upAxis, else y).
        required: false
        schema:
          $ref: '#/components/schemas/UpChoice'
      - name: device
        in: query
        description: Where the bake runs; in the service, the kind of worker that may run the job.
        required: false
        schema:
          $ref: '#/components/schemas/DeviceChoice'
      - name: plane-band
        in: query
        description: 'paper: upper bound of the plane test, e <= r (radius) or e <= 1 world unit (literal).'
        required: false
        schema:
          $ref: '#/components/schemas/PlaneBand'
      - name: angle-max
        in: query
        description: 'paper: the angle that maps to fully open: `data` (the cloud''s largest) or degrees.'
        required: false
        schema:
          type: string
        example: data
      - name: k-smallest
        in: query
        description: 'paper: average the k smallest angles.'
        required: false
        schema:
          type: integer
          default: 1
          maximum: 16
          minimum: 1
      - name: color-depth
        in: query
        description: 'PLY output: bits per colour channel (8 reads everywhere; 16 bands less in dark tones).'
        required: false
        schema:
          $ref: '#/components/schemas/ColorDepth'
      - name: rgb-shade
        in: query
        description: 'LAS/LAZ output: also write the baked shade into RGB (the AO is its own `ao` dimension).'
        required: false
        schema:
          type: boolean
          default: false
      - name: output
        in: query
        description: |-
          The result's format (default `glb`), kept with the job: the result route answers in
          it, with its media type.
        required: false
        schema:
          type: string
          enum:
          - glb
          - gltf
          - ply
          - usda
          - usdz
          - las
          - laz
      - name: format
        in: query
        description: |-
          The model's format. Needed for an `application/octet-stream` or multipart body whose
          first bytes do not show it (OBJ and XYZ text are recognised by their first line);
          when given, it overrides the `Content-Type`.
        required: false
        schema:
          type: string
          enum:
          - glb
          - gltf
          - ply
          - obj
          - xyz
          - usd
          - usda
          - usdc
          - usdz
          - las
          - e57
          - laz
      requestBody:
        description: 'The model. Its format: the `format` query parameter when given, else the `Content-Type` when that is a model type, else (`application/octet-stream`, or the multipart part''s own type or file name) recognised from its first bytes.'
        content:
          application/e57:
            schema:
              type: string
              format: binary
          application/octet-stream:
            schema:
              type: string
              format: binary
          application/vnd.las:
            schema:
              type: string
              format: binary
          application/vnd.laszip:
            schema:
              type: string
              format: binary
          application/x-ply:
            schema:
              type: string
              format: binary
          model/gltf+json:
            schema:
              type: object
              description: A glTF JSON document, its buffers as data URIs (the service fetches nothing)
              additionalProperties: true
          model/gltf-binary:
            schema:
              type: string
              format: binary
          model/obj:
            schema:
              type: string
              format: binary
          model/vnd.usd:
            schema:
              type: string
              format: binary
          model/vnd.usda:
            schema:
              type: string
              format: binary
          model/vnd.usdc:
            schema:
              type: string
              format: binary
          model/vnd.usdz+zip:
            schema:
              type: string
              format: binary
          multipart/form-data:
            schema:
              type: object
              required:
              - file
              properties:
                file:
                  type: string
                  format: binary
          text/plain:
            schema:
              type: string
              format: binary
        required: true
      responses:
        '202':
          description: Queued; `Location` is the job's URL.
          headers:
            Location:
              schema:
                type: string
              description: /v1/jobs/{id}
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobCreated'
        '400':
          description: Bad option
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: Missing or unknown bearer token
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '408':
          description: The body came too slowly
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Body or point count over the limit
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unknown format
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Queue full
          headers:
            Retry-After:
              schema:
                type: integer
                format: int64
                minimum: 0
              description: Seconds
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: No worker, or shutting down
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/jobs/{id}:
    get:
      tags:
      - jobs
      summary: A job's status and progress.
      operationId: get_job
      parameters:
      - name: id
        in: path
        description: The job id (UUID)
        required: true
        schema:
          type: string
      responses:
        '200':
          description: The job
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobView'
        '401':
          description: Missing or unknown bearer token
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: No such job (or its result expired)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
    delete:
      tags:
      - jobs
      summary: Cancel a job (queued or running), or delete a finished one and its result.
      operationId: delete_job
      parameters:
      - name: id
        in: path
        description: The job id (UUID)
        required: true
        schema:
          type: string
      responses:
        '200':
          description: 'Was queued: now cancelled'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobView'
        '202':
          description: 'Running: cancel requested, it ends `cancelled` at the bake''s next check'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobView'
        '204':
          description: 'Was finished: the job and its result are deleted'
        '401':
          description: Missing or unknown bearer token
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: No such job
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
  /v1/jobs/{id}/result:
    get:
      tags:
      - jobs
      summary: A succeeded job's baked asset.
      operationId: get_result
      parameters:
      - name: id
        in: path
        description: The job id (UUID)
        required: true
        schema:
          type: string
      responses:
        '200':
          description: The baked asset, with the media type of the job's `output` format (`application/octet-stream` when the request's `Accept` names that and not the format's type)
          content:
            application/octet-stream:
              schema:
                type: string
                format: binary
            model/gltf-binary:
              schema:
                type: string
                format: binary
            model/gltf+json:
              schema:
                type: string
                format: binary
            application/x-ply:
              schema:
                type: string
                format: binary
            model/vnd.usda:
              schema:
                type: string
                format: binary
            model/vnd.usdz+zip:
              schema:
                type: string
                format: binary
            application/vnd.las:
              schema:
                type: string
                format: binary
            application/vnd.laszip:
              schema:
                type: string
                format: binary
        '401':
          description: Missing or unknown bearer token
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: No such job (or its result expired)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '405':
          description: The path has no such method
          headers:
            Allow:
              schema:
                type: string
              description: The methods the path has
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: 'Not done: queued, running, failed or cancelled'
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - {}
      - bearer: []
components:
  schemas:
    Alive:
      type: object
      description: '`/livez`''s answer.'
      required:
      - status
      properties:
        status:
          type: string
          description: Always `ok`.
    ColorDepth:
      type: string
      description: |-
        Bits per colour channel in PLY output (`--color-depth`): 8 by default, which every
        point-cloud tool reads; 16 on request (dark tones band less).
      enum:
      - '8'
      - '16'
    DeviceChoice:
      type: string
      description: Where a bake runs (`--device`).
      enum:
      - auto
      - cpu
      - gpu
    DeviceView:
      type: object
      description: A device in `/readyz`.
      required:
      - name
      - workers
      - threads
      properties:
        accepts:
          type: array
          items:
            type: string
          description: The `device` choices its workers take (`auto`, `cpu`, `gpu`).
        adapter:
          type:
          - string
          - 'null'
          description: The GPU adapter's name, e.g. `NVIDIA H100 80GB HBM3` (absent for the CPU).
        backend:
          type:
          - string
          - 'null'
          description: The graphics API the adapter runs on, e.g. `vulkan` (absent for the CPU).
        device_type:
          type:
          - string
          - 'null'
          description: |-
            `discrete`, `integrated`, `virtual`, `cpu` (a software adapter such as lavapipe) or
            `other` (absent for the CPU).
        name:
          type: string
          description: |-
            `cpu`, or `gpu0`, `gpu1`, ... (the adapter's place in wgpu's enumeration): the `device`
            label of the metrics.
        threads:
          type: integer
          description: rayon threads per worker (CPU); 0 when the device has no worker.
          minimum: 0
        workers:
          type: integer
          description: Workers bound to this device that are up.
          minimum: 0
    EffectName:
      type: string
      description: An effect's name in `--effects` (SPEC section 8); `ao` is always on and may be named.
      enum:
      - ao
      - bent_normals
      - ground
      - multibounce
    JobCreated:
      type: object
      description: '`POST /v1/jobs`''s answer.'
      required:
      - id
      - status
      properties:
        id:
          type: string
          format: uuid
        status:
          $ref: '#/components/schemas/Status'
    JobView:
      type: object
      description: The JSON of `GET /v1/jobs/{id}`.
      required:
      - id
      - status
      - progress
      - attempts
      properties:
        attempts:
          type: integer
          format: int64
          description: 'Times a worker claimed the job (more than 1: a worker was lost and the job ran again).'
        error:
          oneOf:
          - $ref: '#/components/schemas/Problem'
            description: Why the job failed (or was cancelled by the service), as a problem object.
          - type: 'null'
        id:
          type: string
          format: uuid
        progress:
          type: number
          format: float
          description: |-
            Fraction of the bake done, in [0, 1] (back to 0 when the job runs again after its
            worker was lost).
        report:
          type:
          - object
          - 'null'
          description: The stage report (SPEC section 8) of a succeeded job.
        status:
          $ref: '#/components/schemas/Status'
    Method:
      type: string
      description: The estimator of a bake (`--method`).
      enum:
      - paper
      - horizon
      - raycast
    NodeView:
      type: object
      description: A node in `/readyz`.
      required:
      - id
      - role
      - devices
      properties:
        devices:
          type: array
          items:
            $ref: '#/components/schemas/DeviceView'
        id:
          type: string
        role:
          type: string
          description: '`api` (serves the API, perhaps with local workers) or `worker`.'
    NormalsMode:
      type: string
      description: Which normals a bake uses (`--normals`).
      enum:
      - auto
      - keep
      - pca
      - paper
    PlaneBand:
      type: string
      description: Upper bound of the plane test `e <= band` (`--plane-band`).
      enum:
      - radius
      - literal
    Problem:
      type: object
      description: The RFC 9457 body.
      required:
      - type
      - title
      - status
      - detail
      properties:
        detail:
          type: string
          description: This occurrence, in words.
        status:
          type: integer
          format: int32
          description: The HTTP status.
          minimum: 0
        title:
          type: string
          description: The kind, in words.
        type:
          type: string
          description: A URI naming the kind of problem (`urn:aobake:problem:...`; not meant to be fetched).
    QueueView:
      type: object
      description: The queue in `/readyz`.
      required:
      - queued
      - running
      - capacity
      properties:
        capacity:
          type: integer
          minimum: 0
        queued:
          type: integer
          minimum: 0
        running:
          type: integer
          minimum: 0
    Ready:
      type: object
      description: '`/readyz`''s answer.'
      required:
      - ready
      - node
      - devices
      - nodes
      - queue
      - store
      properties:
        devices:
          type: array
          items:
            $ref: '#/components/schemas/DeviceView'
          description: The fleet's devices, with their live workers.
        node:
          type: string
          description: This node's id.
        nodes:
          type: array
          items:
            $ref: '#/components/schemas/NodeView'
          description: The live nodes (this one first) and their devices.
        queue:
          $ref: '#/components/schemas/QueueView'
          description: The job store's queue (every node sees the same).
        ready:
          type: boolean
          description: Whether this node accepts jobs, both stores answer and a worker of the fleet is up.
        store:
          $ref: '#/components/schemas/StoreView'
    Status:
      type: string
      description: Where a job is in its life.
      enum:
      - queued
      - running
      - succeeded
      - failed
      - cancelled
    StoreView:
      type: object
      description: The stores in `/readyz`.
      required:
      - queue
      - blobs
      properties:
        blobs:
          type: string
          description: The blob store (a folder or `s3://bucket/prefix`).
        blobs_error:
          type:
          - string
          - 'null'
          description: Why the blob store did not answer, when it did not.
        queue:
          type: string
          description: The job store (`sqlite://...` or `postgres://...`, without a password).
        queue_error:
          type:
          - string
          - 'null'
          description: Why the job store did not answer, when it did not.
    UpChoice:
      type: string
      description: 'The up axis as asked for (`--up`): one of the axes, or the input''s.'
      enum:
      - auto
      - y
      - z
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
