"""`ogd serve` through the standard OpenAI client (the `openai` package), as tests/tests/e2e/serve.rs runs it.

Asks the server, greedily, the same question with a JPEG image twice (plain and streamed), then sends
bad requests (raw, for the ones the client would refuse to send) and checks each gets a 4xx with an
OpenAI-style JSON error, and that the server answers again afterwards. Prints one JSON object:
{"models", "text", "finish", "usage", "stream_text", "stream_finish", "stream_usage", "errors", "after"}.

    python openai_client_check.py --base-url http://127.0.0.1:PORT/v1 --image f.jpg --prompt ... \
        --max-tokens 12 [--api-key KEY] [--max-body-bytes N]
"""

import argparse
import base64
import json
import urllib.error
import urllib.request

import openai
from openai import OpenAI


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--base-url", required=True)
    ap.add_argument("--image", required=True)
    ap.add_argument("--prompt", required=True)
    ap.add_argument("--max-tokens", type=int, default=12)
    ap.add_argument("--api-key", default="unused")
    ap.add_argument("--max-body-bytes", type=int, default=1 << 20)
    a = ap.parse_args()

    client = OpenAI(base_url=a.base_url, api_key=a.api_key, max_retries=0, timeout=120)
    models = [m.id for m in client.models.list().data]
    with open(a.image, "rb") as f:
        url = "data:image/jpeg;base64," + base64.b64encode(f.read()).decode()
    messages = [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}}, {"type": "text", "text": a.prompt}]}]
    ask = dict(model=models[0], messages=messages, max_tokens=a.max_tokens, temperature=0)

    r = client.chat.completions.create(**ask)
    out = {"models": models, "text": r.choices[0].message.content, "finish": r.choices[0].finish_reason, "usage": r.usage.model_dump()}

    pieces, finish, usage = [], None, None
    for chunk in client.chat.completions.create(**ask, stream=True):
        if chunk.usage is not None:
            usage = chunk.usage.model_dump()
        for c in chunk.choices:
            if c.delta.content:
                pieces.append(c.delta.content)
            if c.finish_reason:
                finish = c.finish_reason
    out.update(stream_text="".join(pieces), stream_finish=finish, stream_usage=usage, stream_pieces=len(pieces))

    errors = {}
    # Through the client: an empty conversation, an unknown model, a bad temperature.
    for name, kwargs in [
        ("empty_messages", dict(ask, messages=[])),
        ("unknown_model", dict(ask, model="no-such-model")),
        ("bad_temperature", dict(ask, temperature=7.5)),
        ("bad_image", dict(ask, messages=[{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "data:image/jpeg;base64,AAAA"}}, {"type": "text", "text": "x"}]}])),
    ]:
        try:
            client.chat.completions.create(**kwargs)
            errors[name] = {"status": 200}
        except openai.APIStatusError as e:
            errors[name] = {"status": e.status_code, "body": e.response.json()}

    # Raw: a body that is not JSON, and one over the size limit.
    def raw(body, key=a.api_key):
        req = urllib.request.Request(a.base_url + "/chat/completions", data=body, method="POST", headers={"Content-Type": "application/json", "Authorization": "Bearer " + key})
        try:
            with urllib.request.urlopen(req, timeout=60) as resp:
                return {"status": resp.status}
        except urllib.error.HTTPError as e:
            return {"status": e.code, "body": json.loads(e.read().decode() or "null")}

    errors["not_json"] = raw(b"{not json")
    errors["too_large"] = raw(json.dumps({"messages": [{"role": "user", "content": "x" * (a.max_body_bytes + 10)}]}).encode())
    errors["wrong_key"] = raw(json.dumps({"messages": [{"role": "user", "content": "x"}]}).encode(), key="wrong")
    out["errors"] = errors

    # And it keeps serving.
    out["after"] = client.chat.completions.create(**ask).choices[0].message.content
    print(json.dumps(out))


if __name__ == "__main__":
    main()
