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

    Every answer of every route, errors included, has an `x-request-id` header
    (`components/headers/RequestId`). Requests hyper cannot frame (a malformed request line
    or header, a `Content-Length` that is not a number or is given twice) are answered
    before any route runs with `400` and an empty body, then the connection is closed.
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
        `image/webp`) or as the only part, `image`, of a `multipart/form-data` form (another
        part is 400 `invalid_field`: parameters go in the query string). The format is detected from the bytes; the declared image type is not
        trusted. The image's pixel count is checked from its header before any pixel is
        decoded.

        Order of checks: `k` and other query parameters (400), Content-Type (415), declared
        Content-Length (413), admission (429), then the upload (413 past
        `limits.max_body_bytes`), decoding (400/413/415/422), description and search.
        At most `limits.max_concurrent` images are described at once; up to
        `limits.queue` more requests wait (or upload) for a slot; beyond that a request is
        refused at once with 429. The whole request must finish within
        `limits.request_timeout_ms` (504).

        On a sequence database (started on a database with a `DB.seq.json` sidecar), the
        image is matched as a one-frame query sequence (im2seq): `seqvlad` and `mean`
        databases answer with candidates that are database sequences, each given by its
        centre frame (`id` is the sequence's row, `path` its centre frame); a `cat`
        database of F > 1 frames, or a `clip` database (a clip model that describes
        exactly F frames at once), cannot match one image and answers 409 `needs_sequence`.
        Only `test_method=hard_resize` is available on a sequence database (409
        `test_method_unsupported` otherwise).

        `test_method` picks how the query is described and matched, exactly as
        `vgloc eval --test-method` does (same crops, same merging, so the same ranking
        for the same image). The backbone is compiled once per input size; the server
        keeps the 8 most recently used sizes compiled (`single_query` gives one size per
        aspect ratio), so a first request at a new size is slower.
      parameters:
        - name: k
          in: query
          required: false
          description: |
            Number of candidates to return (fewer if the database is smaller). Default
            `limits.default_k` (10). `k=0`, a non-integer or `k` above `limits.max_k`
            (100 by default) is refused with 400 `invalid_parameter`, whose message gives
            the maximum; `k` is not silently capped. Any query parameter other than `k`,
            `test_method`, `majority_weight`, `nprobe`, `ef_search`, `near` and `radius_m`
            is refused with 400 `unknown_parameter`.
          schema:
            type: integer
            minimum: 1
            maximum: 100
            default: 10
        - name: test_method
          in: query
          required: false
          description: |
            Test-time method (thesis §4.7): `hard_resize` (resize to the database input
            size), `single_query` (aspect ratio kept, shorter side = the database's
            shorter side), `central_crop` (largest central crop with the database aspect
            ratio), `five_crops` (mean descriptor of five square crops), `nearest_crop`
            (five crops each retrieve, each image keeps its best score),
            `majority_voting` (five crops each retrieve, candidates several crops agree on
            are promoted). The spellings `vgloc eval` accepts (`maj_voting`,
            `five_crops_mean`, dashes) work too; another value is 400
            `invalid_parameter`, whose message lists the methods.
          schema:
            type: string
            enum:
              - hard_resize
              - single_query
              - central_crop
              - five_crops
              - nearest_crop
              - majority_voting
            default: hard_resize
        - name: majority_weight
          in: query
          required: false
          description: |
            Distance decrease per vote of `majority_voting` (`vgloc eval
            --majority-weight`), a number from 0 to 1000 (otherwise 400
            `invalid_parameter`; past the distances of unit descriptors, every weight ranks
            alike).
            The other test methods check it and ignore it, as indexes without inverted
            lists ignore `nprobe`.
          schema:
            type: number
            minimum: 0
            maximum: 1000
            default: 0.01
        - $ref: "#/components/parameters/nprobe"
        - $ref: "#/components/parameters/ef_search"
        - $ref: "#/components/parameters/geo_prior"
      requestBody:
        required: true
        content:
          image/jpeg:
            schema:
              type: string
              format: binary
              minLength: 1
              contentMediaType: image/jpeg
          image/png:
            schema:
              type: string
              format: binary
              minLength: 1
              contentMediaType: image/png
          image/webp:
            schema:
              type: string
              format: binary
              minLength: 1
              contentMediaType: image/webp
          multipart/form-data:
            schema:
              type: object
              additionalProperties: false
              required: [image]
              properties:
                image:
                  type: string
                  format: binary
                  minLength: 1
                  description: The photo (JPEG, PNG or WebP).
            encoding:
              image:
                contentType: image/jpeg, image/png, image/webp
      responses:
        "200":
          description: Ranked candidates.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/LocalizeResponse"
        "400":
          description: |
            `invalid_parameter` (k out of range or not an integer, k given twice, an
            unknown `test_method`, `majority_weight` negative or not a number, `near`
            not `LAT,LON` or without `radius_m`), `unknown_parameter`, `aspect_ratio_too_large` (a
            `test_method` other than `hard_resize` would scale the image, shorter side to
            the database's, past 16 times the database's input pixels), `empty_body` (no image bytes), `bad_multipart` (not a valid
            form, or no boundary), `missing_image` (a form without an `image` field),
            `invalid_field` (a form part other than `image`, or two `image` parts),
            `bad_request` (e.g. a Content-Length that is not a number), `body_read_error`
            (the upload broke off).
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "409":
          description: |
            `needs_sequence`: the loaded database is a `cat` sequence database of F > 1
            frames or a `clip` one; send F frames to `POST /localize-seq`. `test_method_unsupported`: a
            `test_method` other than `hard_resize` on a sequence database.
            `near_unplaceable`: a `near` prior on a database whose geotags carry no UTM zone.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "413":
          description: |
            `payload_too_large`: the body is over `limits.max_body_bytes` (declared or
            counted while reading). `image_too_large`: the image header declares more than
            `limits.max_image_pixels` pixels or a side over 16384 pixels (refused before
            decoding). `too_many_pixels`: over `limits.max_request_pixels`.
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
          description: "`corrupt_image`: a JPEG/PNG/WebP that is truncated or corrupt. `too_many_scans`: a JPEG with more scans than `limits.max_jpeg_scans` (a progressive scan bomb), counted before any is decoded."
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
  /localize-seq:
    post:
      operationId: localizeSeq
      summary: Localize a sequence of consecutive frames
      description: |
        Needs a server started on a sequence database (`vgloc index --seq-len F`, which
        writes the `DB.seq.json` sidecar); on a single-image database the answer is 409
        `not_a_sequence_database`.

        The body is a `multipart/form-data` form with one part named `frame` per frame, in
        frame order, and no other part (400 `invalid_field`); 1 to `limits.max_seq_frames` (16 by
        default) frames. How many frames a query may have depends on the database's
        sequence aggregator (`GET /v1/info` → `sequence`): `seqvlad` and `mean` take any
        number (the descriptor has a fixed size), `cat` exactly the database's sequence
        length F (its descriptor concatenates F frames), `clip` exactly the F frames its
        clip model takes (a TimeSformer's input is N×F×3×H×W, F fixed when it was built);
        otherwise 400 `wrong_frame_count`, whose message gives the expected and the given
        count.
        Frames may differ in size: each is resized to the network input, as single
        images are. Each frame is checked like the image of `POST /localize` (format from
        the bytes, pixel count from the header before decoding); an error about one frame
        names it in the message, numbered from 1 in part order (`frame 3 of 5: ...`).

        Order of checks: `k` and other query parameters (400), sequence database (409),
        Content-Type (415), declared Content-Length (413), admission (429), the upload
        (413 past `limits.max_body_bytes`, for the whole form), the number of frames (400),
        decoding each frame (400/413/415/422), description and search. A sequence takes
        one extraction slot. The whole request must finish within
        `limits.request_timeout_ms` (504).
      parameters:
        - name: k
          in: query
          required: false
          description: |
            Number of database sequences to return; as for `POST /localize` (default
            `limits.default_k`, 1 to `limits.max_k`, otherwise 400).
          schema:
            type: integer
            minimum: 1
            maximum: 100
            default: 10
        - $ref: "#/components/parameters/nprobe"
        - $ref: "#/components/parameters/ef_search"
        - $ref: "#/components/parameters/geo_prior"
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              additionalProperties: false
              required: [frame]
              properties:
                frame:
                  type: array
                  description: The frames (JPEG, PNG or WebP), one part each, in frame order.
                  minItems: 1
                  maxItems: 16
                  items:
                    type: string
                    format: binary
                    minLength: 1
            encoding:
              frame:
                contentType: image/jpeg, image/png, image/webp
      responses:
        "200":
          description: Ranked database sequences.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/LocalizeSeqResponse"
        "400":
          description: |
            `invalid_parameter`, `unknown_parameter` (as for `/localize`), `bad_multipart`
            (not a valid form, or no boundary), `missing_frames` (no part named `frame`),
            `too_many_frames` (more than `limits.max_seq_frames`), `wrong_frame_count` (a
            `cat` or `clip` database needs exactly F frames), `empty_body` (a frame part without
            bytes; the message names the frame), `invalid_field` (a part other than
            `frame`), `bad_request`, `body_read_error`.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "409":
          description: |
            `not_a_sequence_database`: the loaded database has no `.seq.json` sidecar; use
            `POST /localize`, or start the server on a sequence database.
            `near_unplaceable`: a `near` prior on a database whose geotags carry no UTM zone.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "413":
          description: |
            `payload_too_large`: the whole form is over `limits.max_body_bytes`.
            `image_too_large`: a frame's header declares more than
            `limits.max_image_pixels` pixels or a side over 16384 pixels (the message
            names the frame). `too_many_pixels`: the frames' headers declare more than
            `limits.max_request_pixels` pixels together (refused before any is decoded).
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "415":
          description: |
            `unsupported_media_type`: the Content-Type is not `multipart/form-data`.
            `unsupported_image_format`: a frame is not JPEG, PNG or WebP (the message names
            the frame).
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "422":
          description: "`corrupt_image`: a frame is truncated or corrupt (the message names the frame). `too_many_scans`: a frame is a JPEG with more scans than `limits.max_jpeg_scans`."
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
        once shutdown has begun (in-flight requests still finish); 503
        `database_unavailable` while a Milvus database does not answer (200 again once it
        does).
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
        `decode`, `extract`, `match`, `total` (answered `POST /localize`),
        `vgloc_seq_stage_duration_seconds{stage}` (the same stages for answered
        `POST /localize-seq`, one observation per sequence),
        `vgloc_http_requests_in_flight`, `vgloc_localize_admitted`,
        `vgloc_extractions_running`, `vgloc_ready`, `vgloc_database_images`,
        `vgloc_database_memory_bytes` (both follow `POST /v1/images`),
        `vgloc_database_images_added` (images added since start), `vgloc_descriptor_dim`,
        `vgloc_sized_pipelines` (backbones compiled for other input sizes held by the
        test-time method cache), `vgloc_sized_pipeline_compilations` (such compilations
        since start; steady while requests hit the cache) and
        `vgloc_model_info{model,aggregator,index_type,version,runtime}` (always 1).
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
      description: |
        `database_images` and `database_memory_bytes` are live: they count the images
        added with `POST /v1/images`.
      responses:
        "200":
          description: What is loaded.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Info"
        "503":
          $ref: "#/components/responses/NotReady"
  /v1/images:
    post:
      operationId: addImage
      summary: Add one geotagged image to the loaded database (admin)
      description: |
        Needs `Authorization: Bearer TOKEN` (the token of `admin.token_file` or
        `VGLOC_ADMIN_TOKEN`); with no token configured the answer is 403
        `admin_disabled`. The image is described with the database's pipeline
        (`hard_resize`) and added to the index without a rebuild (Flat, IVF, PQ, IVFPQ and
        HNSW indexes take new vectors with their trained quantizers / graph). It is found
        by the next `POST /localize` and kept in RAM: `POST /v1/snapshot` writes it to
        disk. A sequence database answers 409 `sequence_database`.

        The body is `multipart/form-data` with a part `image` (JPEG, PNG or WebP, at least
        one byte) and the text fields below, in one of three forms (the `oneOf`):
        - a UTM position with its zone: `utm_east` 100 000 to 900 000 m and `utm_north`
          0 to 10 000 000 m (what a 6° zone holds, either hemisphere), `utm_zone`;
        - a zone-less position (UTM without its zone, or a local metric frame such as
          VPR-Bench's pseudo-UTM): `utm_east` and `utm_north` within ±10 000 000 m;
        - `lat` (−80 to 84, where UTM applies) and `lon` alone: the server converts them
          into the database's zone (409 `zone_mismatch` for a database without zones, or a
          place its zone cannot hold).
        Also accepted, outside the schema, whose JSON Schema cannot compare numbers or
        spell the grammar: `lat` and `lon` beside a UTM position, when they name the same
        place within 25 m (else 422 `invalid_geotag`); and the
        `@utm_east@utm_north@zone@band@lat@lon@...` file-name convention of the datasets,
        read from `name` or else from the file name of the `image` part when no position
        field is given, under the same rules. The image is recorded as `uploaded/NAME`
        (default `uploaded/ROW.EXT`). Its UTM zone must be the database's (409
        `zone_mismatch`: a conflict with the database, which the request alone cannot
        show): a database whose images carry a zone takes no image without one, and the
        other way round. RELIABILITY.md lists every geotag rule.

        Order of checks: token (403/401), readiness (503), sequence database (409), query
        parameters (none allowed, 400), Content-Type (415), declared Content-Length (413),
        admission (429), the upload (413 past `limits.max_body_bytes`), the fields (400 for
        the form's shape, 422 `invalid_geotag` for a position no database may hold),
        decoding (400/413/415/422), description and insertion. The image takes an
        extraction slot like a `POST /localize`, within `limits.request_timeout_ms` (504).
      security:
        - bearerAuth: []
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              additionalProperties: false
              required: [image]
              properties:
                image:
                  type: string
                  format: binary
                  minLength: 1
                  description: The photo (JPEG, PNG or WebP).
                utm_east:
                  type: number
                  minimum: -10000000
                  maximum: 10000000
                  description: UTM easting in metres (100 000 to 900 000 with a zone).
                utm_north:
                  type: number
                  minimum: -10000000
                  maximum: 10000000
                  description: UTM northing in metres (0 to 10 000 000 with a zone).
                utm_zone:
                  type: string
                  pattern: "^(0?[1-9]|[1-5][0-9]|60)[C-HJ-NP-Xc-hj-np-x]?$"
                  description: UTM zone such as `33T` or `33` (number 1 to 60, optional latitude band C to X without I and O).
                lat:
                  type: number
                  minimum: -80
                  maximum: 84
                  description: WGS84 latitude (with lon, without a UTM position).
                lon:
                  type: number
                  minimum: -180
                  maximum: 180
                  description: WGS84 longitude (with lat, without a UTM position).
                name:
                  type: string
                  pattern: "^(?=[\\s\\S]*[^\\s.])(?![\\s\\S]*\\.\\.)[^/\\\\\\u0000-\\u001f\\u007f-\\u009f]{1,200}$"
                  description: |
                    File name to record (under `uploaded/`): 1 to 200 characters, not only
                    spaces and dots, no path separator, no `..`, no control character.
              oneOf:
                - title: UTM position with its zone
                  required: [utm_east, utm_north, utm_zone]
                  properties:
                    utm_east: {minimum: 100000, maximum: 900000}
                    utm_north: {minimum: 0, maximum: 10000000}
                    lat: false
                    lon: false
                - title: Zone-less position (UTM without its zone, or a local frame)
                  required: [utm_east, utm_north]
                  properties: {utm_zone: false, lat: false, lon: false}
                - title: Latitude and longitude, converted into the database's zone
                  required: [lat, lon]
                  properties: {utm_east: false, utm_north: false, utm_zone: false}
            encoding:
              image:
                contentType: image/jpeg, image/png, image/webp
      responses:
        "201":
          description: The image was added.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Added"
          links:
            FindTheAddedImage:
              operationId: localize
              description: |
                The same image sent to `POST /localize` finds the added row: its `id` is a
                candidate (with `hard_resize` and no prior, the top one, score 1 for inner
                product, unless identical images tie).
              requestBody: "$request.body#/image"
        "400":
          description: |
            `invalid_field` (no position, only one of utm_east/utm_north or of lat/lon,
            utm_zone with lat/lon alone, a bad name, an unknown or repeated field),
            `missing_image`,
            `bad_multipart`, `empty_body` (an empty image part), `unknown_parameter`,
            `bad_request`, `body_read_error`. The database is unchanged.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/AdminDisabled"
        "409":
          description: |
            `sequence_database`: adding to a sequence database is not supported.
            `zone_mismatch`: the UTM zone (or its absence) differs from the database's.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "413":
          description: "`payload_too_large` (the form), `image_too_large` (the image's pixel count, or a side over 16384 pixels) or `too_many_pixels` (over `limits.max_request_pixels`)."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "415":
          description: |
            `unsupported_media_type`: the body is not `multipart/form-data`.
            `unsupported_image_format`: the image is not JPEG, PNG or WebP.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "422":
          description: |
            `invalid_geotag`: a position no database may hold, naming the field and the rule
            (a number that is not finite, outside what a UTM zone holds, a zone or band that
            does not exist, a latitude outside −80 to 84 or a longitude outside ±180, lat/lon
            more than 25 m from the UTM position). `corrupt_image`: the image is truncated or
            corrupt. `too_many_scans`: a JPEG with more scans than `limits.max_jpeg_scans`.
            Nothing is added.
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
  /v1/snapshot:
    post:
      operationId: snapshot
      summary: Write the loaded database to disk (admin)
      description: |
        Needs `Authorization: Bearer TOKEN`, as `POST /v1/images`. Writes the database
        held in RAM, added images included, to `admin.snapshot_path` (default: the file
        the server loaded, which it replaces) atomically: a temporary file in the same
        folder, synced, then renamed over the target, so a reader sees the old file or the
        new one, never a partial one. Adds wait while the file is written; searches go
        on. Snapshots run one at a time. The request body is ignored. No request timeout
        applies (the write would go on anyway).
      security:
        - bearerAuth: []
      responses:
        "200":
          description: The file was written.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Snapshot"
        "400":
          description: "`unknown_parameter`: the endpoint takes no query parameters."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/AdminDisabled"
        "409":
          description: "`sequence_database`: a sequence database cannot change; there is nothing to snapshot."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "500":
          $ref: "#/components/responses/Internal"
        "503":
          $ref: "#/components/responses/NotReady"
  /:
    get:
      operationId: page
      summary: The web page
      description: |
        One HTML page, embedded in the binary with its scripts, styles and the vendored
        Leaflet map library (`/ui/{asset}`): nothing is fetched from the internet. Drop a
        photo (a sequence database: frames) to localize it with `POST /localize` (or
        `POST /localize-seq`); the page shows the candidates with their thumbnails
        (`GET /v1/images/{id}`, when `[ui] serve_images` is on), the estimate, the
        timings and a map of `GET /v1/positions`, in UTM metres or on `[ui] tile_url`
        tiles. Served with a Content-Security-Policy that allows only this server (and the
        tile origin).
      responses:
        "200":
          description: The page.
          content:
            text/html:
              schema:
                type: string
  /ui/{asset}:
    get:
      operationId: asset
      summary: A file of the page
      parameters:
        - name: asset
          in: path
          required: true
          schema:
            type: string
            enum: [app.js, map.js, geo.js, app.css, leaflet.js, leaflet.css, LICENSE-leaflet.txt]
      responses:
        "200":
          description: The file (JavaScript, CSS, or Leaflet's BSD-2-Clause licence).
          content:
            text/javascript:
              schema:
                type: string
            text/css:
              schema:
                type: string
            text/plain:
              schema:
                type: string
        "404":
          description: "`not_found`: no such asset; the message lists them."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
  /v1/ui:
    get:
      operationId: uiInfo
      summary: What the page may show
      description: The `[ui]` settings (no secret is among them) and the test methods.
      responses:
        "200":
          description: The settings.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/UiInfo"
  /v1/positions:
    get:
      operationId: positions
      summary: Every database position, for the map
      description: |
        The UTM position of every database row (a sequence database: each sequence's
        centre frame), in row order, live (rows added with `POST /v1/images` included).
        At most 200000 positions: a larger database lists every `stride`-th row.
      responses:
        "200":
          description: The positions.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Positions"
        "503":
          $ref: "#/components/responses/NotReady"
  /v1/images/{id}:
    get:
      operationId: databaseImage
      summary: The image of a database row (or a thumbnail)
      description: |
        Off unless `[ui] serve_images = true` (`VGLOC_UI_SERVE_IMAGES=true`): 403
        `images_disabled`. Answers the file the database recorded for row `id` (a sequence
        database: the row's centre frame) as it is on disk, or with `max_side` a JPEG
        thumbnail whose longer side is at most `max_side` pixels (never enlarged). A
        relative recorded path is read from the server's working directory, else from the
        database file's folder. Only rows of the loaded database are served: `id` must be
        a row number in decimal digits, so `..`, absolute paths, signs and anything else
        answer 404 `image_not_found`, as do rows out of range and rows whose file is
        missing or not a JPEG, PNG or WebP image. Decoding for a thumbnail obeys
        `limits.max_image_pixels` and takes an admission slot (429 when all are busy).
      parameters:
        - name: id
          in: path
          required: true
          description: A database row, 0 to `database_images` − 1 (candidates' `id`).
          schema:
            type: string
            pattern: "^[0-9]+$"
        - name: max_side
          in: query
          required: false
          description: Longest side of a thumbnail, 1 to 1024 (`max_thumbnail_side` of `/v1/ui`); otherwise 400 `invalid_parameter`.
          schema:
            type: integer
            minimum: 1
            maximum: 1024
      responses:
        "200":
          description: The image (thumbnails are always JPEG).
          headers:
            Cache-Control:
              description: "`private, max-age=300`."
              schema:
                type: string
          content:
            image/jpeg:
              schema:
                type: string
                format: binary
            image/png:
              schema:
                type: string
                format: binary
            image/webp:
              schema:
                type: string
                format: binary
        "400":
          description: |
            `invalid_parameter` (`max_side` out of range, given twice), `unknown_parameter`
            (any other query parameter) or `bad_request` (a path that is not valid UTF-8).
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "403":
          description: "`images_disabled`: `[ui] serve_images` is off (the default)."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "404":
          description: |
            `image_not_found`: `id` is not a row of the loaded database, or the row's file
            cannot be read or is not a JPEG, PNG or WebP image (so rows added with
            `POST /v1/images`, whose bytes the server does not keep, answer 404).
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "413":
          description: "`image_too_large`: the row's image exceeds `limits.max_image_pixels`, or `too_many_pixels` (thumbnails only)."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "422":
          description: "`corrupt_image`: the row's file cannot be decoded (thumbnails only)."
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Error"
        "429":
          description: "`overloaded`: every request slot is busy; retry later."
          headers:
            Retry-After:
              description: Seconds to wait.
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
components:
  parameters:
    nprobe:
      name: nprobe
      in: query
      required: false
      description: |
        Inverted lists visited per query by an IVF or IMI index (ignored by the others).
        Default `search.nprobe` of the configuration (16); 1 to `search.max_nprobe`
        (4096), otherwise 400 `invalid_parameter`. More lists: higher recall, slower.
      schema:
        type: integer
        minimum: 1
        maximum: 4096
        default: 16
    ef_search:
      name: ef_search
      in: query
      required: false
      description: |
        Candidate list size of an HNSW search (ignored by the others; raised to `k` when
        smaller). Default `search.ef_search` (64); 1 to `search.max_ef_search` (4096),
        otherwise 400 `invalid_parameter`.
      schema:
        type: integer
        minimum: 1
        maximum: 4096
        default: 64
    geo_prior:
      name: geo_prior
      in: query
      required: false
      style: form
      explode: true
      description: |
        The geographic prior, sent as two query parameters, `near=LAT,LON&radius_m=R` (an
        object parameter in OpenAPI's exploded `form` style: its properties are the
        parameters; there is no `geo_prior` key). Both or neither: one without the other is
        400 `invalid_parameter`. Only database images within `radius_m` metres of the point
        are ranked. The point is placed in the database's UTM zone (409
        `near_unplaceable` when its geotags carry none). In RAM every image inside the
        circle is ranked by the score the index stores for it (Flat: exactly the full
        ranking cut to the circle); in Milvus the square around the circle is a scalar
        filter and the circle is cut from it, with the search limit grown until `k` images
        inside are found.
      schema:
        type: object
        additionalProperties: false
        required: [near, radius_m]
        properties:
          near:
            type: string
            description: |
              `LAT,LON` in WGS84 degrees, decimal notation (latitude within ±90, longitude
              within ±180; the comma may be sent as `%2C`); anything else is 400
              `invalid_parameter`.
            pattern: "^-?(90(\\.0+)?|[0-8]?[0-9](\\.[0-9]+)?),-?(180(\\.0+)?|(1[0-7][0-9]|[0-9]?[0-9])(\\.[0-9]+)?)$"
            example: "41.8932,12.4764"
          radius_m:
            type: number
            exclusiveMinimum: 0
            description: Radius in metres (> 0).
  headers:
    RequestId:
      description: >-
        The request's id: the client's `x-request-id` when it is 1 to 64 printable ASCII
        characters without spaces, else one made by the server. It is also in the
        request's log lines.
      schema:
        type: string
        minLength: 1
        maxLength: 64
  securitySchemes:
    bearerAuth:
      type: http
      scheme: bearer
      description: |
        The admin token: `admin.token_file` in the configuration, or `VGLOC_ADMIN_TOKEN`
        (which wins). Compared in constant time; never logged.
  responses:
    Unauthorized:
      description: "`unauthorized`: no `Authorization: Bearer` header, or a wrong token."
      headers:
        WWW-Authenticate:
          description: "`Bearer realm=\"vgloc\"`."
          schema:
            type: string
      content:
        application/json:
          schema:
            $ref: "#/components/schemas/Error"
    AdminDisabled:
      description: "`admin_disabled`: no admin token is configured, so the admin endpoints are off."
      content:
        application/json:
          schema:
            $ref: "#/components/schemas/Error"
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
      description: "`not_ready`: the model and database are loading, or the server is shutting down; `database_unavailable`: the Milvus database does not answer."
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
                - admin_disabled
                - aspect_ratio_too_large
                - bad_multipart
                - bad_request
                - body_read_error
                - corrupt_image
                - database_unavailable
                - empty_body
                - image_not_found
                - engine_database
                - image_too_large
                - images_disabled
                - internal
                - invalid_field
                - invalid_geotag
                - invalid_parameter
                - method_not_allowed
                - missing_frames
                - missing_image
                - near_unplaceable
                - needs_sequence
                - not_a_sequence_database
                - not_found
                - not_ready
                - overloaded
                - payload_too_large
                - sequence_database
                - test_method_unsupported
                - timeout
                - cancelled
                - too_many_frames
                - too_many_pixels
                - too_many_scans
                - unauthorized
                - unknown_parameter
                - unsupported_image_format
                - unsupported_media_type
                - wrong_frame_count
                - zone_mismatch
                - error
              description: Stable machine-readable code (`error` for an unexpected status).
            message:
              type: string
              description: What went wrong and, where possible, how to fix it.
    UiInfo:
      type: object
      additionalProperties: false
      required: [serve_images, max_thumbnail_side, tile_url, tile_attribution, test_methods]
      properties:
        serve_images:
          type: boolean
          description: Whether `GET /v1/images/{id}` answers (`[ui] serve_images`).
        max_thumbnail_side:
          type: integer
          description: Largest `max_side` of `GET /v1/images/{id}`.
        tile_url:
          type: [string, "null"]
          description: Map tile URL template (`{z}`, `{x}`, `{y}`); null for UTM metres.
        tile_attribution:
          type: [string, "null"]
        test_methods:
          type: array
          items:
            type: string
    Positions:
      type: object
      additionalProperties: false
      required: [total, stride, utm_zone, east, north]
      properties:
        total:
          type: integer
          description: Rows in the database.
        stride:
          type: integer
          description: Every `stride`-th row is listed (1 up to 200000 rows).
        utm_zone:
          type: [string, "null"]
          description: The database's UTM zone such as `33T`; null when its names have none.
        east:
          type: array
          items:
            type: number
          description: UTM eastings in metres, row `i × stride` at index `i`.
        north:
          type: array
          items:
            type: number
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
      required: [candidates, test_method, estimate, timings_ms]
      properties:
        candidates:
          type: array
          description: Best first; at most k.
          items:
            $ref: "#/components/schemas/Candidate"
        test_method:
          type: string
          description: The test-time method used (the `test_method` parameter, canonical name).
          enum:
            - hard_resize
            - single_query
            - central_crop
            - five_crops
            - nearest_crop
            - majority_voting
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
          description: >-
            Image path as recorded by `vgloc index`, made public: a relative path as recorded (less
            anything up to its last `..`), an absolute one cut to its folder and file name; never
            an absolute path of the server. Its file name holds the geotag.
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
    LocalizeSeqResponse:
      type: object
      additionalProperties: false
      required: [candidates, estimate, timings_ms]
      properties:
        candidates:
          type: array
          description: Database sequences, best first; at most k.
          items:
            $ref: "#/components/schemas/SeqCandidate"
        estimate:
          description: The centre frame's position of the top-1 sequence (null for an empty database).
          oneOf:
            - $ref: "#/components/schemas/Estimate"
            - type: "null"
        timings_ms:
          $ref: "#/components/schemas/Timings"
    SeqCandidate:
      type: object
      additionalProperties: false
      required: [rank, id, score, utm_east, utm_north, utm_zone, centre_path, frames]
      description: One database sequence; its position is its centre frame's.
      properties:
        rank:
          type: integer
          minimum: 1
        id:
          type: integer
          minimum: 0
          description: Row of the sequence in the database.
        score:
          type: number
          description: Similarity of the sequence descriptors, as `Candidate.score`.
        utm_east:
          type: number
          description: UTM easting of the centre frame in metres.
        utm_north:
          type: number
          description: UTM northing of the centre frame in metres.
        utm_zone:
          type: [string, "null"]
        lat:
          type: number
          description: WGS84 latitude of the centre frame; only when its file name has one.
        lon:
          type: number
          description: WGS84 longitude of the centre frame; only when its file name has one.
        centre_path:
          type: string
          description: Path of the centre frame, made public as `Candidate.path`.
        frames:
          type: array
          description: Every frame of the sequence, in frame order.
          items:
            $ref: "#/components/schemas/SeqFrame"
    SeqFrame:
      type: object
      additionalProperties: false
      required: [id, path, utm_east, utm_north]
      properties:
        id:
          type: integer
          minimum: 0
          description: Index of the frame among the database frames (the `.seq.json` sidecar).
        path:
          type: string
        utm_east:
          type: number
        utm_north:
          type: number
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
        - runtime
        - runtime_threads
        - input_height
        - input_width
        - input_fit
        - aggregator
        - pca_dim
        - descriptor_dim
        - metric
        - index_type
        - database_images
        - database_memory_bytes
        - backend
        - limits
        - search
      properties:
        version:
          type: string
        model:
          type: string
          description: Backbone name.
        model_sha256:
          type: string
        runtime:
          type: string
          enum: [tract, onnxruntime]
          description: |
            The engine that runs the backbone (`runtime` in the configuration, `VGLOC_RUNTIME`,
            `--runtime`; `auto` resolves to onnxruntime when its library is found).
        runtime_threads:
          type: object
          additionalProperties: false
          required: [per_run, solo]
          description: |
            Intra-op threads of one extraction while others run (`per_run`: the cores divided
            by `limits.max_concurrent`) and of a lone one (`solo`: all the cores).
          properties:
            per_run:
              type: integer
            solo:
              type: integer
        input_height:
          type: integer
          description: Network input height; images are resized to it.
        input_width:
          type: integer
        input_fit:
          type: object
          description: >-
            How an image reaches input_height × input_width: `resize` (straight to it), or
            `round_to_multiple` (first to height × width, then each side to the nearest
            multiple, as MegaLoc's forward rounds to 14).
          required: [kind]
          properties:
            kind:
              type: string
              enum: [resize, round_to_multiple]
            height:
              type: integer
            width:
              type: integer
            multiple:
              type: integer
        aggregator:
          type: string
          description: e.g. `gem(p=3,l2=before_pool)`, `netvlad(k=64)`, `crn(k=64)`, `rrm`, `convap(out=512,2x2)`, `mixvpr(1024x4,depth=4,15x20)`, `salad(64x128+256)`, `boq(proj=512,q=64,layers=2,rows=32)`, `none`.
        aggregator_params:
          type: integer
          minimum: 0
          description: Parameters of the aggregation head (0 for MAC, SPoC, R-MAC and `none`).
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
          description: Bytes of descriptors held in RAM (0 for a Milvus database).
        backend:
          type: string
          enum: [ram, milvus]
          description: "`ram`: a `.vgdb` file loaded into this process; `milvus`: a collection searched in Milvus."
        sequence:
          type: object
          additionalProperties: false
          required: [aggregator, frames_per_sequence, query_frames, database_frames]
          description: |
            Only for a sequence database (rows are sequences; `database_images` counts
            sequences).
          properties:
            aggregator:
              type: string
              enum: [seqvlad, cat, mean, fc, transformer, clip]
            layer:
              type: string
              description: "The trained layer of `fc` and `transformer` (`fc 336→112`, `transformer 6 blocks × 16 heads, d 112, ff 448`); absent for the others."
            frames_per_sequence:
              type: integer
              description: Frames per database sequence F.
            query_frames:
              type: string
              description: "What `POST /localize-seq` accepts: `exactly F` (cat, fc, transformer, clip) or `1 or more`."
            database_frames:
              type: integer
        limits:
          $ref: "#/components/schemas/Limits"
        search:
          type: object
          additionalProperties: false
          required: [nprobe, ef_search, max_nprobe, max_ef_search]
          description: The `[search]` section in force (defaults and maxima of a request's knobs).
          properties:
            nprobe:
              type: integer
            ef_search:
              type: integer
            max_nprobe:
              type: integer
            max_ef_search:
              type: integer
    Limits:
      type: object
      additionalProperties: false
      required:
        - max_body_bytes
        - max_image_pixels
        - max_jpeg_scans
        - max_request_pixels
        - max_inflight_pixels
        - request_timeout_ms
        - max_concurrent
        - queue
        - default_k
        - max_k
        - max_seq_frames
      description: The `[limits]` section in force (max_concurrent resolved to a number).
      properties:
        max_body_bytes:
          type: integer
        max_image_pixels:
          type: integer
        max_jpeg_scans:
          type: integer
          description: Most scans one JPEG may have (more, 422 `too_many_scans`).
        max_request_pixels:
          type: integer
          description: Most pixels the images of one request may decode to together.
        max_inflight_pixels:
          type: integer
          description: Most decoded pixels held by all requests at once.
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
        max_seq_frames:
          type: integer
    Added:
      type: object
      additionalProperties: false
      required: [id, path, utm_east, utm_north, utm_zone, database_images, database_memory_bytes]
      properties:
        id:
          type: integer
          minimum: 0
          description: Row of the new image (the `id` `POST /localize` reports).
        path:
          type: string
          description: The recorded path, `uploaded/NAME`.
        utm_east:
          type: number
        utm_north:
          type: number
        utm_zone:
          type: [string, "null"]
        database_images:
          type: integer
          description: Images in the database now.
        database_memory_bytes:
          type: integer
          description: Descriptor bytes held in RAM now.
    Snapshot:
      type: object
      additionalProperties: false
      required: [path, images, bytes, ms]
      properties:
        path:
          type: string
          description: The name of the file written (not its folder).
        images:
          type: integer
          description: Images in the file.
        bytes:
          type: integer
          description: Size of the file.
        ms:
          type: number
          description: Time taken, in milliseconds.
