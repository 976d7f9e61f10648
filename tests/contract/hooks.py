"""Schemathesis hooks of `.ci/checks.d/50-schemathesis.sh` (loaded via SCHEMATHESIS_HOOKS).

openapi.yaml says that an image body is a JPEG, PNG or WebP file; JSON Schema cannot say
what makes bytes a decodable image, so schemathesis is told here how to make one: a real
street photo of the synthetic city (VGLOC_CONTRACT_PHOTOS, a folder of JPEGs), resized to a
drawn size and encoded in the drawn format. Without this, the schema-valid bodies it sends
would be random bytes (415) or its built-in 1x1 pixel files.

Sizes stay within what the contract accepts for every test method: sides of 24 to 320
pixels, aspect ratio at most 3 (openapi.yaml: a non-`hard_resize` method refuses images
whose shorter-side scaling passes 16 times the database's input pixels).
"""

import atexit
import io
import os
from pathlib import Path

import schemathesis
from hypothesis import strategies as st
from PIL import Image

_folder = Path(os.environ["VGLOC_CONTRACT_PHOTOS"])
_PHOTOS = [Image.open(p).convert("RGB") for p in sorted(_folder.glob("*.jpg"))[:8]]
if not _PHOTOS:
    raise SystemExit(f"no JPEG photos in {_folder}")


@st.composite
def _photo(draw, fmt: str) -> bytes:
    base = draw(st.sampled_from(_PHOTOS))
    width = draw(st.integers(24, 320))
    height = draw(st.integers(max(24, -(-width // 3)), min(320, width * 3)))
    img = base.resize((width, height))
    out = io.BytesIO()
    if fmt == "JPEG":
        img.save(out, format=fmt, quality=draw(st.integers(40, 95)))
    else:
        img.save(out, format=fmt)
    return out.getvalue()


for _media, _fmt in [("image/jpeg", "JPEG"), ("image/png", "PNG"), ("image/webp", "WEBP")]:
    schemathesis.openapi.media_type(_media, _photo(_fmt))


DROPPED = 0


@schemathesis.hook
def filter_case(context, case) -> bool:
    """Drops the one kind of case schemathesis 4.32.5 mislabels as schema-valid.

    Its coverage phase builds a multipart body whose parts use the media types above from
    the schema's top-level `required` alone, filling every other required property with ""
    whatever its type, and sends it as a positive case: `utm_east: ""` is not a number, and
    a `POST /v1/images` body with the image alone matches none of its `oneOf` forms, so the
    body is schema-invalid and the server is right to refuse it. Exactly those cases
    (positive, a number property "" or none of the `oneOf` forms' required fields) are
    dropped; every other case, negative ones with "" included, is sent.
    """
    global DROPPED
    meta = case.meta
    if meta is None or meta.generation.mode.is_negative or not isinstance(case.body, dict):
        return True
    content = case.operation.definition.raw.get("requestBody", {}).get("content", {})
    schema = content.get(case.media_type or "", {}).get("schema", {})
    numbers = [
        name
        for name, prop in schema.get("properties", {}).items()
        if prop.get("type") in ("number", "integer")
    ]
    blank_number = any(case.body.get(name) == "" for name in numbers)
    # A body with none of the fields any `oneOf` form requires (e.g. the image alone).
    forms = [f.get("required", []) for f in schema.get("oneOf", []) if isinstance(f, dict)]
    no_form = bool(forms) and not any(all(k in case.body for k in req) for req in forms)
    if not (blank_number or no_form):
        return True
    DROPPED += 1
    return False


def _ids_and_scores(response):
    try:
        candidates = response.json()["candidates"]
    except (ValueError, KeyError, TypeError):
        return [], []
    return [c["id"] for c in candidates], [c["score"] for c in candidates]


@schemathesis.check
def added_image_is_found(ctx, response, case):
    """`POST /localize` of the image just added (the FindTheAddedImage link) answers its row.

    Only where the ranking must put it first: the child request is the parent's image,
    `hard_resize`, no geographic prior. Identical images added before may tie with it (the
    same photo drawn twice); then every candidate has the top score.
    """
    if case.operation.label != "POST /localize" or response.status_code != 200:
        return None
    internals = getattr(ctx, "internals", None)
    parent = internals.find_parent(case_id=case.id) if internals is not None else None
    if parent is None or parent.operation.label != "POST /v1/images":
        return None
    parent_response = internals.find_response(case_id=parent.id)
    if parent_response is None or parent_response.status_code != 201:
        return None
    image = parent.body.get("image") if isinstance(parent.body, dict) else None
    sent = case.body.get("image") if isinstance(case.body, dict) else case.body
    query = case.query or {}
    if image is None or sent != image or "near" in query:
        return None
    if query.get("test_method", "hard_resize") != "hard_resize":
        return None
    added = parent_response.json()["id"]
    ids, scores = _ids_and_scores(response)
    if added in ids or (scores and min(scores) >= scores[0] - 1e-4 and len(ids) == int(query.get("k", len(ids)))):
        FOUND.append(added)
        return None
    raise AssertionError(f"row {added} was just added with this image, but /localize answered {ids} (scores {scores})")


FOUND = []


@atexit.register
def _summary() -> None:
    report = os.environ.get("VGLOC_CONTRACT_REPORT")
    if report:
        Path(report).write_text(f"{DROPPED} {len(FOUND)}\n")
    print(
        f"hooks: {DROPPED} mislabelled positive cases dropped; "
        f"FindTheAddedImage: {len(FOUND)} added rows found by POST /localize"
    )
