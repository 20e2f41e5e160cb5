# Test-only additions to compose.yaml for tests/deploy/test_stack.py (`make deploy-test`).
#
# orgweb: the organization's own web server, for its http-01 domain proof. The registry fetches
#   http://orgweb:8000/.well-known/openflame-challenge/<token> (its
#   OPENFLAME_REGISTRY_CHALLENGE_HTTP_OVERRIDES maps the domain there) over the compose network;
#   the test writes the token into $ORGWEB_DIR on the host. It runs the registry image's Python.
# Health checks every 2 s instead of 10-15 s, so that start-up and recovery are not spent waiting
# for the next probe (Docker Engine >= 25 would use compose.yaml's start_interval instead).
services:
  orgweb:
    image: openflame/registry:0.1.0
    pull_policy: never
    # Python as PID 1 ignores SIGTERM (no handler); SIGINT ends http.server at once.
    stop_signal: SIGINT
    command: ["python", "-m", "http.server", "8000", "--bind", "0.0.0.0", "--directory", "/srv/www"]
    volumes:
      - ${ORGWEB_DIR:?ORGWEB_DIR is the test's web root}:/srv/www:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/', timeout=2)"]
      interval: 2s
      timeout: 3s
      retries: 5
      start_period: 10s
  postgis:
    healthcheck:
      interval: 2s
  registry:
    healthcheck:
      interval: 2s
  coredns:
    healthcheck:
      interval: 2s
  node:
    healthcheck:
      interval: 2s
