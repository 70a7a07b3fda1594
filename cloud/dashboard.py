"""The pit-crew dashboard's server side: its pages, its static files and the login.

The pages are plain HTML/CSS/JavaScript modules in ``cloud/web/`` (no build step, no
CDN: every asset is served from the package) that read the API v1 and the live stream.
With ``--api-tokens`` a page without a valid ``sungate_token`` cookie redirects to the
login form; the form sets the cookie (HttpOnly, SameSite=Strict, Secure over TLS), so
the browser authenticates the API calls of the page like a bearer token would.
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import quote

from aiohttp import web

from cloud.auth import ApiTokens

WEB_DIR = Path(__file__).with_name("web")
TOKEN_COOKIE = "sungate_token"
COOKIE_MAX_AGE_S = 7 * 86400  # a race week
PUBLIC_PATHS = frozenset({"/login", "/logout"})
# Every asset from this server, no inline script or style: nothing else can run or load.
CSP = ("default-src 'self'; img-src 'self' data:; connect-src 'self'; "
       "frame-ancestors 'none'; base-uri 'none'; form-action 'self'")
STATIC = "/static/"


def is_page(path: str) -> bool:
    """A dashboard page (redirected to the login form, not refused with 401)."""
    return path == "/" or path.startswith("/vehicles/")


def login_redirect(path: str) -> web.HTTPFound:
    """To the login form, coming back to ``path`` after."""
    return web.HTTPFound(f"/login?next={quote(path, safe='/')}")


class Dashboard:
    """The page routes; ``tokens`` None means no login (loopback only)."""

    def __init__(self, tokens: ApiTokens | None) -> None:
        self.tokens = tokens

    def add_routes(self, router: web.UrlDispatcher) -> None:
        """Pages, login and static files."""
        router.add_get("/", self.fleet)
        router.add_get("/vehicles/{id}", self.car)
        router.add_get("/login", self.login_form)
        router.add_post("/login", self.login)
        router.add_post("/logout", self.logout)
        router.add_static(STATIC, WEB_DIR, append_version=False)

    async def fleet(self, request: web.Request) -> web.FileResponse:
        """Every vehicle."""
        return page("fleet.html")

    async def car(self, request: web.Request) -> web.FileResponse:
        """One car (the page reads its id from the URL)."""
        return page("car.html")

    async def login_form(self, request: web.Request) -> web.StreamResponse:
        """The form; without tokens there is nothing to log in to."""
        if self.tokens is None:
            raise web.HTTPFound("/")
        return page("login.html")

    async def login(self, request: web.Request) -> web.StreamResponse:
        """Check the token; set the cookie and go back where the user came from."""
        if self.tokens is None:
            raise web.HTTPFound("/")
        form = await request.post()
        token = form.get("token")
        target = _safe_next(request.query.get("next", "/"))
        if not isinstance(token, str) or self.tokens.caller(token) is None:
            raise web.HTTPFound(f"/login?error=1&next={quote(target, safe='/')}")
        response = web.HTTPFound(target)
        response.set_cookie(TOKEN_COOKIE, token, max_age=COOKIE_MAX_AGE_S, httponly=True,
                            samesite="Strict", secure=request.secure, path="/")
        raise response

    async def logout(self, request: web.Request) -> web.StreamResponse:
        """Forget the cookie."""
        response = web.HTTPFound("/login" if self.tokens is not None else "/")
        response.del_cookie(TOKEN_COOKIE, path="/")
        raise response


def page(name: str) -> web.FileResponse:
    """An HTML page of the package, under the content security policy."""
    return web.FileResponse(WEB_DIR / name, headers={"Content-Security-Policy": CSP,
                                                     "X-Content-Type-Options": "nosniff",
                                                     "Cache-Control": "no-cache"})


def _safe_next(target: str) -> str:
    """Only a path on this server (no open redirect to another site)."""
    if not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/"
    return target
