"""`ogd serve` answered over plain HTTP (urllib: for the GPU machine, which has no `openai` package):
the greedy answer to a prompt with one JPEG, plain and streamed (server-sent events), must equal the
text of `ogd generate --json` given in --want. Prints one line; exits 1 on a mismatch.

    python serve_check_raw.py --base-url http://127.0.0.1:PORT/v1 --image f.jpg --prompt ... --max-tokens 12 --want generate.json
"""

import argparse
import base64
import json
import sys
import urllib.request


def post(url, body):
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST", headers={"Content-Type": "application/json"})
    return urllib.request.urlopen(req, timeout=300)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--base-url", required=True)
    ap.add_argument("--image", required=True)
    ap.add_argument("--prompt", required=True)
    ap.add_argument("--max-tokens", type=int, default=12)
    ap.add_argument("--want", required=True)
    a = ap.parse_args()
    want = json.load(open(a.want))["text"]
    with open(a.image, "rb") as f:
        url = "data:image/jpeg;base64," + base64.b64encode(f.read()).decode()
    body = {"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}}, {"type": "text", "text": a.prompt}]}], "max_tokens": a.max_tokens, "temperature": 0}
    with post(a.base_url + "/chat/completions", body) as r:
        plain = json.load(r)["choices"][0]["message"]["content"]
    pieces = []
    with post(a.base_url + "/chat/completions", dict(body, stream=True)) as r:
        for line in r:
            line = line.decode().strip()
            if line.startswith("data: ") and line != "data: [DONE]":
                for c in json.loads(line[6:])["choices"]:
                    pieces.append(c["delta"].get("content") or "")
    streamed = "".join(pieces)
    ok = plain == want and streamed == want
    print(json.dumps({"equal": ok, "want": want, "plain": plain, "streamed": streamed}))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
