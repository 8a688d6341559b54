"""OpenAPI fuzz of the REST API with schemathesis: at least 1,000 generated requests, 0 answers 5xx.

Every operation of the proxy's own ``/openapi.json`` gets positive cases (valid by the schema) and
negative ones (schemathesis breaks the schema on purpose: wrong types, out-of-range numbers, bad
bodies); most carry the token so that the write endpoints are really exercised, a share carry none
or a wrong one (they must be 401, never 5xx). A real upstream and a connected robot exist, so the
session endpoints see a live session too. Figures are printed with the prefix ``RELIABILITY``.
"""

from __future__ import annotations

import math
import sys
import tempfile
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable

from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.server import ProxyServer

sys.path.insert(0, str(Path(__file__).parent))
from reliability_kit import D, PacedRobot, ScriptedUpstream

TOKEN = "fuzz-token-0123456789"
MIN_CASES = 1000

pytestmark = pytest.mark.slow  # ~20-40 s: more than a thousand HTTP round trips, some calibrations


@pytest.fixture(scope="module")
def live() -> Iterator[ProxyServer]:
    with tempfile.TemporaryDirectory() as tmp, ScriptedUpstream() as upstream:
        Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=D, name="box").to_json(Path(tmp) / "box.json")
        cfg = ProxyConfig(upstream=upstream.url, port=0, token=TOKEN, contract=str(Path(tmp) / "box.json"),
                          db_path=Path(tmp) / "fuzz.db", log_level="critical", body_idle_timeout=2.0)
        with ProxyServer(cfg) as srv:
            robot = PacedRobot(srv.ws_url, hz=5.0).start()  # a live session for /v1/sessions
            try:
                yield srv
            finally:
                robot.stop()


def test_openapi_fuzz_answers_no_5xx(live: ProxyServer) -> None:
    schema = schemathesis.openapi.from_url(f"{live.http_url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12, [op.label for op in operations]
    per_mode = math.ceil(MIN_CASES / len(operations))  # both modes: about twice MIN_CASES in all
    statuses: Counter[int] = Counter()
    server_errors: list[str] = []
    auth_headers = st.sampled_from([{"Authorization": f"Bearer {TOKEN}"}] * 6
                                   + [{"Authorization": "Bearer wrong-0123"}, {}])

    def fuzz(op: schemathesis.APIOperation, mode: schemathesis.GenerationMode) -> None:
        @settings(max_examples=per_mode, deadline=None, database=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy(generation_mode=mode), auth=auth_headers)
        def run(case: schemathesis.Case, auth: dict[str, str]) -> None:
            response = case.call(headers={**(case.headers or {}), **auth}, timeout=60)
            statuses[response.status_code] += 1
            if response.status_code >= 500:
                server_errors.append(f"{op.label}: {response.status_code} {response.text[:200]}")

        try:
            run()
        except Unsatisfiable:  # nothing to break (an operation without parameters or body)
            assert mode is schemathesis.GenerationMode.NEGATIVE, op.label

    for op in operations:
        for mode in (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE):
            fuzz(op, mode)

    total = sum(statuses.values())
    print(f"RELIABILITY openapi fuzz: {total} requests over {len(operations)} operations, "
          f"{sum(n for s, n in statuses.items() if s >= 500)} x 5xx; statuses {dict(sorted(statuses.items()))}")
    assert not server_errors, server_errors[:5]
    assert total >= MIN_CASES
    assert statuses[401] > 0 and statuses[200] > 0  # both sides of the token check were exercised
