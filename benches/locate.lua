-- wrk script: POST one image to /v1/locate; prints the request count, errors and latency percentiles.
wrk.method = "POST"
local f = assert(io.open(os.getenv("HEVPR_BODY"), "rb"))
wrk.body = f:read("*all")
f:close()
wrk.headers["Content-Type"] = "application/octet-stream"

function done(summary, latency, requests)
  local e = summary.errors
  io.write(string.format(
    "requests %d non_2xx_or_errors %d rps %.2f p50_ms %.0f p95_ms %.0f p99_ms %.0f max_ms %.0f\n",
    summary.requests, e.status + e.connect + e.read + e.write + e.timeout,
    summary.requests / (summary.duration / 1e6),
    latency:percentile(50) / 1000, latency:percentile(95) / 1000, latency:percentile(99) / 1000,
    latency.max / 1000))
end
