"""The server parts' shared plumbing (not the protocol, not the SDK): :mod:`settings`,
:mod:`asgi` (body limits, headers, error handlers), :mod:`webpages` (the built pages and their
Content-Security-Policy). See deploy/server/README.md."""
