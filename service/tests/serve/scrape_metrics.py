"""Scrapes a semshared metrics server for the metrics test (metrics.rs): prints one JSON object
with the status and body of /live and /ready, and every sample of /metrics as parsed by
prometheus-client's OpenMetrics parser (a parse error fails the script).

    python3 scrape_metrics.py http://127.0.0.1:PORT
"""

import json
import sys
import urllib.error
import urllib.request

from prometheus_client.openmetrics.parser import text_string_to_metric_families


def get(url: str) -> tuple[int, str, str]:
    try:
        with urllib.request.urlopen(url, timeout=10) as response:
            return response.status, response.headers["Content-Type"], response.read().decode()
    except urllib.error.HTTPError as error:
        return error.code, error.headers["Content-Type"], error.read().decode()


def main() -> None:
    base = sys.argv[1]
    out = {}
    for path in ("/live", "/ready"):
        status, _, body = get(base + path)
        out[path] = {"status": status, "body": body}
    status, content_type, text = get(base + "/metrics")
    samples = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            labels = ",".join(f'{k}="{v}"' for k, v in sorted(sample.labels.items()))
            samples[sample.name + (f"{{{labels}}}" if labels else "")] = sample.value
    out["/metrics"] = {"status": status, "content_type": content_type, "samples": samples}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
