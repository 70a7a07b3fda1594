"""The dashboard's server side: pages and assets from the package, the login cookie."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from cloud.auth import ApiTokens, Caller
from cloud.dashboard import WEB_DIR
from tests.cloud.service import VEHICLE, settings_with, with_api
from tests.cloud.test_api import drive  # noqa: F401 - the module's shipped drive

TOKENS = ApiTokens(((b"viewer-token-1", Caller("pits", "viewer")),
                    (b"operator-token-1", Caller("chief", "operator"))))


def test_pages_and_assets_are_served_without_tokens(drive):  # noqa: F811
    async def go(client, rx):
        for path in ("/", f"/vehicles/{VEHICLE}"):
            r = await client.get(path)
            assert r.status == 200 and r.content_type == "text/html", path
            assert "default-src 'self'" in r.headers["Content-Security-Policy"]
            html = await r.text()
            # every asset the page names is served by the receiver, none from elsewhere
            for ref in re.findall(r'(?:src|href)="([^"]+)"', html):
                assert ref.startswith("/"), f"{path} refers outside: {ref}"
                if ref.startswith("/static/"):
                    assert (await client.get(ref)).status == 200, ref
        r = await client.get("/login", allow_redirects=False)
        assert r.status == 302 and r.headers["Location"] == "/"  # no tokens: no login
        me = await (await client.get("/api/v1/me")).json()
        assert me == {"name": "loopback", "role": "operator", "auth": False}
        assert (await client.get("/static/../catalog.py")).status == 404

    with_api(drive[0], go)


def test_every_module_imports_only_files_of_the_package():
    for js in WEB_DIR.glob("*.js"):
        for ref in re.findall(r'from\s+["\']([^"\']+)["\']', js.read_text()):
            assert ref.startswith("./") or ref.startswith("/static/"), f"{js.name}: {ref}"
            assert (WEB_DIR / ref.split("/")[-1]).is_file(), f"{js.name}: {ref} missing"


def test_login_sets_the_cookie_and_logout_clears_it(drive):  # noqa: F811
    async def go(client, rx):
        r = await client.get(f"/vehicles/{VEHICLE}", allow_redirects=False)
        assert r.status == 302
        assert r.headers["Location"] == f"/login?next=/vehicles/{VEHICLE}"
        assert (await client.get("/api/v1/vehicles")).status == 401  # the API is not redirected
        r = await client.get("/login")
        assert r.status == 200 and 'name="token"' in await r.text()
        r = await client.post(f"/login?next=/vehicles/{VEHICLE}", data={"token": "wrong-token"},
                              allow_redirects=False)
        assert r.status == 302 and "error=1" in r.headers["Location"]
        r = await client.post("/login?next=//evil.example/x", data={"token": "viewer-token-1"},
                              allow_redirects=False)
        assert r.status == 302 and r.headers["Location"] == "/"  # no open redirect
        cookie = r.cookies["sungate_token"]
        assert cookie["httponly"] and cookie["samesite"] == "Strict"
        assert (await client.get("/", allow_redirects=False)).status == 200
        me = await (await client.get("/api/v1/me")).json()
        assert me == {"name": "pits", "role": "viewer", "auth": True}
        r = await client.post(f"/api/v1/vehicles/{VEHICLE}/commands", json={"kind": "ping"})
        assert r.status == 403  # a viewer's cookie does not send commands
        r = await client.post("/logout", allow_redirects=False)
        assert r.status == 302 and r.headers["Location"] == "/login"
        assert (await client.get("/", allow_redirects=False)).status == 302

    with_api(drive[0], go, settings=settings_with(TOKENS))


@pytest.mark.parametrize("page", ["fleet.html", "car.html", "login.html"])
def test_pages_exist_in_the_package(page):
    assert (WEB_DIR / page).is_file()


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed: the pure "
                    "JavaScript helpers are also exercised by the browser tests")
def test_the_pure_javascript_helpers():
    res = subprocess.run(["node", "--test", str(WEB_DIR / "tests")], capture_output=True,
                         text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
