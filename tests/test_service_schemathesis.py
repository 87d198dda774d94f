"""schemathesis against the generated OpenAPI schema of a real `sweep serve`: no server errors, and every
response conforms to the schema (status code, content type, headers, body)."""

from __future__ import annotations

import os

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.ports import refused_port
from tests.test_service_support import Service, add_token, tiny_spec


@schemathesis.serializer("application/toml")
def _toml(ctx, value) -> bytes:  # a TOML body is text (generated strings, or the schema's example)
    return value.encode() if isinstance(value, str) else str(value).encode()


# CI runs a fixed sequence of cases (reproducible); SWEEP_FUZZ_RANDOM=1 explores new ones on every run
DERANDOMIZE = not os.environ.get("SWEEP_FUZZ_RANDOM")

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance,
          response_schema_conformance]


@pytest.fixture(scope="module")
def fuzz_service(tmp_path_factory):
    state = tmp_path_factory.mktemp("fuzz-state")
    token = add_token(state, "fuzz")
    # nothing computes (the scheduler is unreachable): generated specs only queue, up to the caps
    with refused_port() as dead:  # the scheduler's address: nothing answers there for the module's life
        service = Service(state, "--scheduler", f"tcp://127.0.0.1:{dead}", "--max-points", "2000",
                          "--max-cells", "40", "--user-max-queued", "5")  # 9 cells x the verdict's 4
        service.token = token
        try:
            service.start(connected=False)
            yield service
        finally:
            service.stop()


@pytest.fixture(scope="module")
def api_schema(fuzz_service):
    return schemathesis.openapi.from_url(fuzz_service.url + "/openapi.json")


def test_api_conforms_to_its_schema(api_schema, fuzz_service):
    # (schemathesis.pytest.from_fixture does not work with pytest 9: each operation runs its own hypothesis test)
    headers = {"Authorization": f"Bearer {fuzz_service.token}"}
    import httpx

    with httpx.Client(base_url=fuzz_service.url + "/v1", headers=headers) as c:  # campaigns for the lists to show
        for cells in (8, 9):
            assert c.post("/campaigns", json=tiny_spec(cells=cells)).status_code == 201
        c.post(f"/campaigns/{c.get('/campaigns').json()['items'][0]['id']}/cancel")
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert len(operations) >= 12
    submits: list[int] = []

    def run(strategy, max_examples: int) -> None:
        @given(case=strategy)
        @settings(max_examples=max_examples, deadline=None, suppress_health_check=list(HealthCheck), database=None,
                  derandomize=DERANDOMIZE)
        def check(case):
            response = case.call_and_validate(headers=headers, checks=CHECKS)
            if case.method == "POST" and case.path == "/v1/campaigns":
                submits.append(response.status_code)

        check()

    for operation in operations:
        run(operation.as_strategy(), 25)
        for strategy in operation.get_strategies_from_examples():  # the schema's own examples
            run(strategy, 5)
    # the schema describes what a spec accepts (axes as numbers, lists or ranges), so generated bodies get past
    # the parser to the size and cap checks, not only to 422
    assert any(code in (201, 409, 413, 429) for code in submits), sorted(set(submits))
    log = fuzz_service.log()
    assert "Traceback" not in log and "database is locked" not in log


def test_the_schema_uses_the_spec_models(api_schema, fuzz_service):
    import httpx

    doc = httpx.get(fuzz_service.url + "/openapi.json").json()
    body = doc["paths"]["/v1/campaigns"]["post"]["requestBody"]["content"]
    assert body["application/json"]["schema"]["$ref"] == "#/components/schemas/CampaignSpec"
    from sweep.spec import CampaignSpec

    spec_schema = CampaignSpec.model_json_schema(ref_template="#/components/schemas/{model}")
    assert doc["components"]["schemas"]["CampaignSpec"]["properties"] == spec_schema["properties"]
    for path in doc["paths"].values():
        for op in path.values():
            for code, resp in op["responses"].items():
                if int(code) >= 400:
                    assert list(resp["content"]) == ["application/problem+json"]
