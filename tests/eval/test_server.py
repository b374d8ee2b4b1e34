"""glad-train serve: openpi-client's own WebsocketClientPolicy gets what the policy answers, one episode per
connection, a new one on reset; a bad request gets the protocol's text error, which the client raises."""

from __future__ import annotations

import numpy as np
import pytest

from glad_train.eval import LiberoPolicy
from glad_train.eval.server import PolicyServer

websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy",
                                              reason="openpi-client (installed --no-deps by make test)")
INSTRUCTION = "put the bowl on the plate"


def test_the_server_answers_what_the_policy_answers(tiny_export):
    server = PolicyServer(LiberoPolicy.load(tiny_export, greedy=True), seed=7)
    port = server.start("127.0.0.1", 0)
    try:
        client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
        assert client.get_server_metadata()["action_horizon"] == 1
        frames = np.random.default_rng(3).integers(0, 256, (3, 256, 256, 3), dtype=np.uint8)
        answers = [client.infer({"observation/image": f, "prompt": INSTRUCTION, "episode_id": 1})["actions"]
                   for f in frames]  # fmt: skip
        restarted = client.infer({"observation/image": frames[0], "prompt": INSTRUCTION, "reset": True})["actions"]
        expected = LiberoPolicy.load(tiny_export, greedy=True)
        for frame, answer in zip(frames, answers, strict=True):
            assert answer.shape == (1, 7)
            np.testing.assert_allclose(answer, expected.act([frame], [INSTRUCTION]), atol=1e-6)
        expected.reset()
        np.testing.assert_allclose(restarted, expected.act([frames[0]], [INSTRUCTION]), atol=1e-6)
        with pytest.raises(RuntimeError, match="KeyError: 'prompt'"):
            client.infer({"observation/image": frames[0]})
    finally:
        server.stop()
