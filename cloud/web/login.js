// The login page: show the error area when the receiver sent us back with ?error=1, and
// keep ?next= on the form's target so the receiver returns to the page that sent us here.

const query = new URLSearchParams(location.search);
const error = document.getElementById("login-error");
if (error && query.has("error")) error.hidden = false;
const next = query.get("next");
const form = document.getElementById("login-form");
if (form && next && next.startsWith("/") && !next.startsWith("//")) {
  form.setAttribute("action", `/login?next=${encodeURIComponent(next)}`);
}
