"""Schemathesis over the whole OpenAPI schema, with and without the token: not one 5xx.

``app.api_fuzz.fuzz_api`` is the same pass ``novaplan bench reliability`` runs with more examples.
"""

from __future__ import annotations

from app.api_fuzz import fuzz_api

EXAMPLES = 5
"""Generated requests per operation, generation mode and token setting (kept small: the test is < 2 min)."""


def test_whole_schema_with_and_without_the_token_never_answers_5xx() -> None:
    report = fuzz_api(examples=EXAMPLES, seed=0)
    assert report.api_5xx == 0, report.failures
    # 12 operations x 2 token settings x EXAMPLES valid requests, plus malformed ones for the 6 with inputs;
    # hypothesis may stop early on operations with few distinct inputs (e.g. no parameters at all).
    assert report.api_requests >= 100, report.to_json()
    assert report.by_status.get(401, 0) > 0  # the token-less pass reached the controlling routes
    assert report.by_status.get(422, 0) > 0 and report.by_status.get(400, 0) > 0  # malformed ones were refused
    assert report.by_status.get(200, 0) > 0
