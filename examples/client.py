#!/usr/bin/env python3
"""A dependency-free client for `pthink serve` (urllib only), the way a Habitat evaluation
loop would call it.

    pthink serve --model models/small &
    python3 examples/client.py --url http://127.0.0.1:8080 --frames 5

In a Habitat loop, replace `fake_frame()` by `observations["rgb"]` (H x W x 3 uint8) and
execute the returned actions with `env.step(...)`: forward_m metres forward, turn_deg degrees
counter-clockwise (negative: clockwise), or stop.
"""
import argparse
import base64
import json
import os
import random
import urllib.error
import urllib.request


class PthinkClient:
    def __init__(self, url, api_key=None, timeout=120):
        self.url = url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout

    def _request(self, method, path, body=None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("content-type", "application/json")
        if self.api_key:
            req.add_header("authorization", "Bearer " + self.api_key)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                raw = resp.read()
                return json.loads(raw) if raw else None
        except urllib.error.HTTPError as e:
            err = json.loads(e.read() or b"{}").get("error", {})
            raise RuntimeError(f"{method} {path}: {e.code} {err.get('code')}: {err.get('message')}") from None

    def model(self):
        return self._request("GET", "/v1/model")

    def act(self, rgb, width, height, instruction=None, episode_id=None, reset=False):
        """rgb: bytes of a height x width x 3 uint8 image. Returns the server's answer."""
        body = {"image": {"format": "rgb8", "width": width, "height": height,
                          "data": base64.b64encode(rgb).decode()}}
        if episode_id is not None:
            body["episode_id"] = episode_id
        if instruction is not None:
            body["instruction"] = instruction
        if reset:
            body["reset"] = True
        return self._request("POST", "/act", body)

    def end(self, episode_id):
        self._request("DELETE", f"/v1/episodes/{episode_id}")


def fake_frame(size, rng):
    return bytes(rng.randrange(256) for _ in range(size * size * 3))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--instruction", default="Walk out of the bedroom and turn left. Stop next to the red table.")
    args = ap.parse_args()
    client = PthinkClient(args.url, os.environ.get("PTHINK_API_KEY"))
    size = client.model()["image_size"]
    rng = random.Random(0)
    episode = None
    for t in range(args.frames):
        ans = client.act(fake_frame(size, rng), size, size,
                         instruction=args.instruction if episode is None else None, episode_id=episode)
        episode = ans["episode_id"]
        names = [a["name"] for a in ans["actions"]]
        print(f"step {ans['step']}: {names}  progress: {ans['progress']['text']!r}  "
              f"{ans['timing_ms']['total']:.1f} ms")
        if "stop" in names:
            break
    client.end(episode)


if __name__ == "__main__":
    main()
