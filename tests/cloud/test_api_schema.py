"""Schemathesis against the served OpenAPI document: a real receiver over HTTP on loopback,
every operation, every answer (errors included) conforming to its documented status codes,
content type and schema, and never a 5xx.

The schema is loaded from the receiver's own ``/api/v1/openapi.json``; each operation is
one test, fed by the operation's schemathesis strategy (positive and negative data).
The receiver has API tokens and the cases carry an operator's: the document declares
bearer/cookie security, and schemathesis's ``ignored_auth`` check sends none or a wrong one
and expects 401/403 (without ``--api-tokens`` loopback callers are simply trusted).
(``schemathesis.pytest.from_fixture`` would do the same, but it rewrites
``request.node._nodeid``, which pytest 9 no longer has.)
"""

from __future__ import annotations

import time
import urllib.request
from collections.abc import Iterator
from typing import Any

import orjson
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.specs.openapi.checks import positive_data_acceptance

from cloud.auth import ApiTokens, Caller
from cloud.openapi import document
from cloud.receiver import ReceiverConfig, ReceiverThread
from tests.cloud.service import SESSION, VEHICLE, shipped_drive

pytestmark = pytest.mark.integration  # a real receiver on loopback sockets

SEGMENT = "seg-000001.mcap"
# what a real client asks: the shipped drive's vehicle, session, segment, topics and fields
REAL_PATH = {"id": VEHICLE, "session": SESSION, "segment": SEGMENT}
REAL_SERIES = [("/power/bus", "power_w"), ("/power/bus", "voltage_v"),
               ("/gateway/health", "uplink.backlog_bytes"), ("/twin/state", "soc")]
OPERATIONS = [(method.upper(), path) for path, item in document()["paths"].items()
              for method in item]
MAX_EXAMPLES = 30
OPERATOR = "operator-token-for-schemathesis"
VIEWER = "viewer-token-for-schemathesis"
TOKENS = ApiTokens(((OPERATOR.encode(), Caller("chief", "operator")),
                    (VIEWER.encode(), Caller("pits", "viewer"))))
AUTH = {"Authorization": f"Bearer {OPERATOR}"}


@pytest.fixture(scope="module")
def receiver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ReceiverThread]:
    tmp = tmp_path_factory.mktemp("api-schema")
    shipped_drive(tmp, 30.0)
    rt = ReceiverThread(ReceiverConfig(tmp / "cloud", http_host="127.0.0.1", http_port=0,
                                       http_rate=1e6, api_tokens=TOKENS)).start()
    try:
        rx = rt.receiver
        assert rx is not None
        end = time.monotonic() + 30
        time.sleep(0.05)
        while not rt.call(lambda: rx.indexer.idle):  # decoded: series data exists
            assert time.monotonic() < end, "decoding did not catch up"
            time.sleep(0.05)
        yield rt
    finally:
        rt.stop()


def base_url(rt: ReceiverThread) -> str:
    assert rt.receiver is not None and rt.receiver.http_port
    return f"http://127.0.0.1:{rt.receiver.http_port}"


@pytest.fixture(scope="module")
def api_schema(receiver: ReceiverThread) -> Any:
    """The schema as served, with hooks steering some cases onto the real data."""
    base = base_url(receiver)
    loaded = schemathesis.openapi.from_url(f"{base}/api/v1/openapi.json", timeout=10)
    loaded.config.update(base_url=base)

    @loaded.hook
    def flatmap_path_parameters(context: Any, path_parameters: dict[str, Any] | None
                                ) -> st.SearchStrategy[dict[str, Any] | None]:
        """Now and then the real vehicle (and, for a segment, its real session and
        segment), so the data paths answer too, not only 404s."""
        if not path_parameters:
            return st.just(path_parameters)
        real = {k: v for k, v in REAL_PATH.items() if k in path_parameters}
        return st.sampled_from([path_parameters, {**path_parameters, "id": VEHICLE},
                                {**path_parameters, **real}])

    @loaded.hook
    def flatmap_query(context: Any, query: dict[str, Any] | None
                      ) -> st.SearchStrategy[dict[str, Any] | None]:
        """Now and then a real topic and field for series, a real vehicle elsewhere.
        A range is kept in order: ``from_ns`` after ``to_ns`` is a documented 400 that the
        document cannot state per parameter (test_api.py checks it)."""
        if not query or not isinstance(query, dict):
            return st.just(query)
        lo, hi = query.get("from_ns"), query.get("to_ns")
        if isinstance(lo, int) and isinstance(hi, int) and lo > hi:
            query = {**query, "from_ns": hi, "to_ns": lo}
        if ("gate_lat" in query) != ("gate_lon" in query):  # they go together (a 400)
            query = {k: v for k, v in query.items() if k not in ("gate_lat", "gate_lon")}
        options = [query]
        if "topic" in query and "field" in query:
            options += [{**query, "topic": t, "field": f} for t, f in REAL_SERIES]
        if "vehicle" in query:
            options.append({**query, "vehicle": VEHICLE})
        return st.sampled_from(options)

    return loaded


def test_the_served_document_is_the_one_in_the_code(receiver: ReceiverThread) -> None:
    """What the operations below were collected from is what the receiver serves."""
    with urllib.request.urlopen(f"{base_url(receiver)}/api/v1/openapi.json",
                                timeout=5) as r:  # public
        assert orjson.loads(r.read()) == orjson.loads(orjson.dumps(document()))


def test_the_real_values_are_real(receiver: ReceiverThread) -> None:
    """The hooks' values hit data: the drive's segment and series exist."""
    base = f"{base_url(receiver)}/api/v1/vehicles/{VEHICLE}"

    def get(url: str) -> Any:
        return urllib.request.urlopen(urllib.request.Request(url, headers=AUTH), timeout=5)

    with get(f"{base}/segments/{SESSION}/{SEGMENT}") as r:
        assert r.status == 200 and r.read(8)
    for topic, field in REAL_SERIES:
        with get(f"{base}/series?topic={topic}&field={field}") as r:
            assert r.status == 200 and orjson.loads(r.read())["values"]


@pytest.mark.parametrize(("method", "path"), OPERATIONS,
                         ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_operation_conforms(api_schema: Any, method: str, path: str) -> None:
    operation = api_schema[path][method]
    strategy = st.one_of(
        operation.as_strategy(schemathesis.GenerationMode.POSITIVE),
        operation.as_strategy(schemathesis.GenerationMode.NEGATIVE))
    statuses: list[int] = []
    excluded = []
    if path == "/api/v1/live":
        # schemathesis speaks plain HTTP: a valid GET without the upgrade gets the
        # documented 400, which must still conform (status, content type, schema)
        excluded.append(positive_data_acceptance)

    @given(case=strategy)
    @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    def run(case: schemathesis.Case) -> None:
        response = case.call_and_validate(headers=AUTH, timeout=10, excluded_checks=excluded)
        statuses.append(response.status_code)

    run()
    assert all(s < 500 for s in statuses)
    if "{id}" in path and method == "GET" and not path.endswith("/live"):
        assert 200 in statuses or 206 in statuses, \
            f"{method} {path}: the real data was never reached ({sorted(set(statuses))})"
