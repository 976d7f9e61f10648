openapi: 3.1.0
info:
  title: vgloc retrieval service
  version: 0.1.0
  description: |
    Visual geo-localization by image retrieval: send a photo, get the most similar
    geotagged database images, best first, and where the time went.

    Started with `vgloc serve` (see `config/default.toml` for every limit).

    Every error, on every route, has the body `{"error":{"code":"...","message":"..."}}`;
    `code` is stable and meant for programs, `message` for people. A path that is not
    listed here answers 404 (`components/responses/NotFound`); a listed path with another
    method answers 405 with an `Allow` header (`components/responses/MethodNotAllowed`).
  license:
    name: MIT
servers:
  - url: http://127.0.0.1:8080
paths:
  /localize:
    post:
      operationId: localize
      summary: Localize one photo
      description: |
        The body is one image, either raw (`Content-Type: image/jpeg`, `image/png` or
        `image/webp`) or as the field `image` of a `multipart/form-data` form (other fields
        are ignored). The format is detected from the bytes; the declared image type is not
        trusted. The image's pixel count is checked from its header before any pixel is
        decoded.

        Order of checks: `k` and other query parameters (400), Content-Type (415), declared
        Content-Length (413), admission (429), then the upload (413 past
        `limits.max_body_bytes`), decoding (400/413/415/422), description and search.
        At most `limits.max_concurrent` images are described at once; up to
        `limits.queue` more requests wait (or upload) for a slot; beyond that a request is
        refused at once with 429. The whole request must finish within
        `limits.request_timeout_ms` (504).
      parameters:
        - name: k
          in: query
          required: false
          description: |
            Number of candidates to return (fewer if the database is smaller). Default
            `limits.default_k` (10). `k=0`, a non-integer or `k` above `limits.max_k`
            (100 by default) is refused with 400 `invalid_parameter`, whose message gives
            the maximum; `k` is not silently capped. Any other query parameter is refused
            with 400 `unknown_parameter`.
          schema:
            type: integer
            minimum: 1
            maximum: 100
            default: 10
      requestBody:
        required: true
        content:
          image/jpeg:
            schema:
              type: string
              contentMediaType: image/jpeg
          image/png:
            schema:
              type: string
              contentMediaType: image/png
          image/webp:
            schema:
              type: string
              contentMediaType: image/webp
          multipart/form-data:
            schema:
              type: object
              required: [image]
              properties:
                image:
                  type: string
                  contentMediaType: application/octet-stream
                  description: The photo (JPEG, PNG or WebP).
      responses:
        "200":
          description: Ranked candidates.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/LocalizeResponse"
        "400":
          description: |
            `invalid_parameter` (k out of range or not an integer, k given twice),
            `unknown_parameter`, `empty_body` (no image bytes), `bad_multipart` (not a valid
            form, or no boundary), `missing_image` (a form without an `image` field),
            `bad_request` (e.g. a Content-Length that is not a number), `body_read_error`
            (the upload broke off).
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "413":
          description: |
            `payload_too_large`: the body is over `limits.max_body_bytes` (declared or
            counted while reading). `image_too_large`: the image header declares more than
            `limits.max_image_pixels` pixels (refused before decoding).
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "415":
          description: |
            `unsupported_media_type`: the Content-Type is missing or not one of the request
            body types. `unsupported_image_format`: the bytes are not JPEG, PNG or WebP.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "422":
          description: "`corrupt_image`: a JPEG/PNG/WebP that is truncated or corrupt."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "429":
          description: "`overloaded`: every admission slot (`max_concurrent + queue`) is taken."
          headers:
            Retry-After:
              description: Seconds to wait before retrying.
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "500":
          $ref: "#/components/responses/Internal"
        "503":
          $ref: "#/components/responses/NotReady"
        "504":
          description: "`timeout`: the request took longer than `limits.request_timeout_ms`."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
  /healthz:
    get:
      operationId: healthz
      summary: Liveness
      description: 200 as long as the process answers, loaded or not.
      responses:
        "200":
          description: Alive.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Status"
  /readyz:
    get:
      operationId: readyz
      summary: Readiness
      description: |
        200 once the model and database are loaded; 503 `not_ready` while they load and
        once shutdown has begun (in-flight requests still finish).
      responses:
        "200":
          description: Ready.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Status"
        "503":
          $ref: "#/components/responses/NotReady"
  /metrics:
    get:
      operationId: metrics
      summary: Prometheus metrics
      description: |
        Text exposition format 0.0.4. Series:
        `vgloc_http_requests_total{route,method,status}` (route is the route template, or
        `unmatched`), `vgloc_stage_duration_seconds{stage}` histogram with stages
        `decode`, `extract`, `match`, `total` (answered localizations),
        `vgloc_http_requests_in_flight`, `vgloc_localize_admitted`,
        `vgloc_extractions_running`, `vgloc_ready`, `vgloc_database_images`,
        `vgloc_database_memory_bytes`, `vgloc_descriptor_dim` and
        `vgloc_model_info{model,aggregator,index_type,version}` (always 1).
      responses:
        "200":
          description: The metrics.
          content:
            text/plain:
              schema:
                type: string
  /v1/info:
    get:
      operationId: info
      summary: Model, database and limits
      responses:
        "200":
          description: What is loaded.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Info"
        "503":
          $ref: "#/components/responses/NotReady"
components:
  responses:
    NotFound:
      description: "`not_found`: no route has this path (any path not listed here)."
      content:
        application/json:
          schema:
            $ref: "#/components/schemas/Error"
    MethodNotAllowed:
      description: "`method_not_allowed`: the path exists with other methods (see `Allow`)."
      headers:
        Allow:
          description: The methods the path accepts.
          schema:
            type: string
      content:
        application/json:
          schema:
            $ref: "#/components/schemas/Error"
    NotReady:
      description: "`not_ready`: the model and database are loading, or the server is shutting down."
      headers:
        Retry-After:
          description: Seconds to wait before retrying.
          schema:
            type: integer
      content:
        application/json:
          schema:
            $ref: "#/components/schemas/Error"
    Internal:
      description: "`internal`: a bug or a failure of the backbone; details are in the server log."
      content:
        application/json:
          schema:
            $ref: "#/components/schemas/Error"
  schemas:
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
              enum:
                - bad_multipart
                - bad_request
                - body_read_error
                - corrupt_image
                - empty_body
                - image_too_large
                - internal
                - invalid_parameter
                - method_not_allowed
                - missing_image
                - not_found
                - not_ready
                - overloaded
                - payload_too_large
                - timeout
                - unknown_parameter
                - unsupported_image_format
                - unsupported_media_type
                - error
              description: Stable machine-readable code (`error` for an unexpected status).
            message:
              type: string
              description: What went wrong and, where possible, how to fix it.
    Status:
      type: object
      additionalProperties: false
      required: [status]
      properties:
        status:
          type: string
          enum: [ok, ready]
    LocalizeResponse:
      type: object
      additionalProperties: false
      required: [candidates, estimate, timings_ms]
      properties:
        candidates:
          type: array
          description: Best first; at most k.
          items:
            $ref: "#/components/schemas/Candidate"
        estimate:
          description: The position of the top-1 candidate (null for an empty database).
          oneOf:
            - $ref: "#/components/schemas/Estimate"
            - type: "null"
        timings_ms:
          $ref: "#/components/schemas/Timings"
    Candidate:
      type: object
      additionalProperties: false
      required: [rank, id, path, utm_east, utm_north, utm_zone, score]
      properties:
        rank:
          type: integer
          minimum: 1
          description: 1 for the best match.
        id:
          type: integer
          minimum: 0
          description: Row of the image in the database (stable for one database file).
        path:
          type: string
          description: Image path as recorded by `vgloc index`; its file name holds the geotag.
        utm_east:
          type: number
          description: UTM easting in metres.
        utm_north:
          type: number
          description: UTM northing in metres.
        utm_zone:
          type: [string, "null"]
          description: UTM zone such as `33T`; null when the file name has none.
        lat:
          type: number
          description: WGS84 latitude; only when the file name has one.
        lon:
          type: number
          description: WGS84 longitude; only when the file name has one.
        score:
          type: number
          description: |
            Similarity: inner product for `metric = inner_product` (higher is closer, 1 for
            an identical image), squared L2 distance for `metric = l2` (lower is closer).
    Estimate:
      type: object
      additionalProperties: false
      required: [utm_east, utm_north]
      properties:
        utm_east:
          type: number
        utm_north:
          type: number
    Timings:
      type: object
      additionalProperties: false
      required: [decode, extract, match, total]
      description: Milliseconds per stage.
      properties:
        decode:
          type: number
        extract:
          type: number
          description: Preprocessing, backbone, aggregation and PCA.
        match:
          type: number
          description: Nearest-neighbour search.
        total:
          type: number
          description: The whole request as seen by the server, upload and wait included.
    Info:
      type: object
      additionalProperties: false
      required:
        - version
        - model
        - model_sha256
        - input_height
        - input_width
        - aggregator
        - pca_dim
        - descriptor_dim
        - metric
        - index_type
        - database_images
        - database_memory_bytes
        - limits
      properties:
        version:
          type: string
        model:
          type: string
          description: Backbone name.
        model_sha256:
          type: string
        input_height:
          type: integer
          description: Network input height; images are resized to it.
        input_width:
          type: integer
        aggregator:
          type: string
          description: e.g. `gem(p=3,l2=before_pool)`, `netvlad(k=64)`, `none`.
        pca_dim:
          type: [integer, "null"]
        descriptor_dim:
          type: integer
        metric:
          type: string
          enum: [inner_product, l2]
        index_type:
          type: string
          description: "The index spec, e.g. `Flat` (exact search), `IVF1024,PQ32`, `HNSW32`."
        database_images:
          type: integer
        database_memory_bytes:
          type: integer
          description: Bytes of descriptors held in RAM.
        limits:
          $ref: "#/components/schemas/Limits"
    Limits:
      type: object
      additionalProperties: false
      required:
        - max_body_bytes
        - max_image_pixels
        - request_timeout_ms
        - max_concurrent
        - queue
        - default_k
        - max_k
      description: The `[limits]` section in force (max_concurrent resolved to a number).
      properties:
        max_body_bytes:
          type: integer
        max_image_pixels:
          type: integer
        request_timeout_ms:
          type: integer
        max_concurrent:
          type: integer
        queue:
          type: integer
        default_k:
          type: integer
        max_k:
          type: integer
