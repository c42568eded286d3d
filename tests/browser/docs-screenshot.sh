#!/usr/bin/env bash
# Makes server/docs/dashboard.png: runs `server demo`, opens its dashboard in headless Chromium
# through chromedriver (plain WebDriver over curl), lets it run, and saves a screenshot.
#
#   cargo build --release -p server && tests/browser/docs-screenshot.sh [OUT.png]
#
# Env: SERVER_BIN (default target/release/server), WAIT_S (seconds before the screenshot,
# default 40), DEMO_ARGS (extra `server demo` flags).
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-server/docs/dashboard.png}
bin=${SERVER_BIN:-target/release/server}
wait_s=${WAIT_S:-40}
http=127.0.0.1:18088
ingest=127.0.0.1:18960
wd_port=19515
wd=http://127.0.0.1:$wd_port
profile=$(mktemp -d)

"$bin" demo --http-listen "$http" --listen "$ingest" --duration $((wait_s + 60)) --report-every 0 ${DEMO_ARGS:-} &
srv=$!
chromedriver --port=$wd_port >/dev/null 2>&1 &
drv=$!
trap 'kill $srv $drv 2>/dev/null || true; rm -rf "$profile"' EXIT

for _ in $(seq 200); do
  if curl -sf "http://$http/api/status" >/dev/null && curl -sf "$wd/status" >/dev/null; then break; fi
  sleep 0.3
done

caps=$(cat <<EOF
{"capabilities":{"alwaysMatch":{"goog:chromeOptions":{"args":["--headless","--no-sandbox","--disable-gpu",
"--disable-background-networking","--disable-component-update","--disable-sync","--no-first-run",
"--disable-dev-shm-usage","--window-size=1500,1100","--user-data-dir=$profile"]}}}}
EOF
)
sid=$(curl -sf -X POST "$wd/session" -H 'Content-Type: application/json' -d "$caps" |
  python3 -c 'import json, sys; print(json.load(sys.stdin)["value"]["sessionId"])')
curl -sf -X POST "$wd/session/$sid/url" -H 'Content-Type: application/json' -d "{\"url\":\"http://$http/\"}" >/dev/null
sleep "$wait_s"
mkdir -p "$(dirname "$out")"
curl -sf "$wd/session/$sid/screenshot" |
  python3 -c 'import base64, json, sys; open(sys.argv[1], "wb").write(base64.b64decode(json.load(sys.stdin)["value"]))' "$out"
curl -sf -X DELETE "$wd/session/$sid" >/dev/null || true
echo "wrote $out"
