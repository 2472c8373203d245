#!/usr/bin/env bash
# Runs schemathesis against `unidwm serve`'s generated OpenAPI document (issue 14): every
# operation with generated valid and invalid requests, checking that no answer is a 5xx and
# that every answer matches the documented status codes, content types and schemas.
#
# Starts the server (the embedded model) on free loopback ports, and stops it at the end.
#   python3 -m venv tools/.venv-proofs && tools/.venv-proofs/bin/pip install -r tools/requirements-proofs.txt
#   tools/schemathesis_check.sh [MAX_EXAMPLES]    (default 150 per operation; a few minutes)
# One worker: Python 3.11's ast.parse is not thread-safe, and hypothesis calls it (a
# "SystemError: AST constructor recursion depth mismatch" with two).
# Env: UNIDWM_BIN (default the newer of target/release/unidwm and target/debug/unidwm),
#      SCHEMATHESIS (default tools/.venv-proofs/bin/schemathesis).
set -euo pipefail
cd "$(dirname "$0")/.."
max_examples="${1:-150}"
bin="${UNIDWM_BIN:-}"
if [[ -z "$bin" ]]; then
    # The newer build: a stale release binary would test old code.
    bin=target/debug/unidwm
    [[ target/release/unidwm -nt "$bin" ]] && bin=target/release/unidwm
fi
st="${SCHEMATHESIS:-tools/.venv-proofs/bin/schemathesis}"
out=tools/out/schemathesis
mkdir -p "$out"

RUST_LOG=warn "$bin" serve --addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 >"$out/server.stdout" 2>"$out/server.log" &
pid=$!
trap 'kill -TERM $pid 2>/dev/null || true; wait $pid 2>/dev/null || true' EXIT
for _ in $(seq 600); do
    grep -q '"listening"' "$out/server.stdout" 2>/dev/null && break
    sleep 0.1
done
addr=$(sed -n 's/.*"http":"\([^"]*\)".*/\1/p' "$out/server.stdout" | head -1)
[[ -n "$addr" ]] || { echo "the server did not start" >&2; cat "$out/server.log" >&2; exit 1; }
for _ in $(seq 1800); do
    [[ "$(curl -s -o /dev/null -w '%{http_code}' "http://$addr/health/ready")" == 200 ]] && break
    sleep 0.1
done
echo "schemathesis: $bin on $addr, $max_examples examples per operation"
"$st" run "http://$addr/openapi.json" \
    --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance \
    --max-examples "$max_examples" \
    --workers 1 \
    --seed 14 \
    --request-timeout 60 \
    --suppress-health-check too_slow,filter_too_much,data_too_large,large_base_example \
    --report junit --report-dir "$out" \
    --no-color
