"""Triton's own client reads the model configuration and the statistics (HTTP and gRPC), and
the statistics count an `infer`."""

import numpy as np
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient


def test_tritonclient_http_config_stats_and_infer(server):
    c = httpclient.InferenceServerClient(server.http.removeprefix("http://"))
    assert c.is_server_ready() and c.is_model_ready("unidwm")
    meta = c.get_server_metadata()
    assert {"model_configuration", "statistics"} <= set(meta["extensions"])
    config = c.get_model_config("unidwm")
    assert config["max_batch_size"] == 8
    assert [i["name"] for i in config["input"]] == ["FRAMES", "EGO", "COMMAND"]
    assert config["input"][0]["dims"] == [-1, -1, -1, 3]
    assert "sequence_batching" in config

    def count():
        stats = c.get_inference_statistics("unidwm")["model_stats"][0]
        return stats["inference_count"], stats["inference_stats"]["success"]["count"]

    before = count()
    frames = np.full((1, 1, 64, 112, 3), 90, np.uint8)
    inp = httpclient.InferInput("FRAMES", frames.shape, "UINT8")
    inp.set_data_from_numpy(frames, binary_data=True)
    out = c.infer("unidwm", [inp], outputs=[httpclient.InferRequestedOutput("TRAJECTORY")])
    assert out.as_numpy("TRAJECTORY").shape == (1, 8, 3)
    assert count() == (before[0] + 1, before[1] + 1)


def test_tritonclient_grpc_config_and_stats(server):
    c = grpcclient.InferenceServerClient(server.grpc)
    config = c.get_model_config("unidwm", as_json=True)["config"]
    assert config["max_batch_size"] == 8
    assert config["input"][0]["data_type"] == "TYPE_UINT8"
    assert config["output"][0]["name"] == "TRAJECTORY"
    assert config["output"][0]["dims"] == ["8", "3"]  # protobuf's JSON writes int64 as text
    before = c.get_inference_statistics("unidwm").model_stats[0].inference_count
    frames = np.full((2, 1, 32, 56, 3), 60, np.uint8)
    inp = grpcclient.InferInput("FRAMES", frames.shape, "UINT8")
    inp.set_data_from_numpy(frames)
    out = c.infer("unidwm", [inp])
    assert out.as_numpy("TRAJECTORY").shape == (2, 8, 3)
    stats = c.get_inference_statistics("unidwm").model_stats[0]
    assert stats.inference_count == before + 2
    assert stats.inference_stats.success.count == stats.inference_count
    assert stats.inference_stats.queue.count == stats.inference_count
    assert stats.inference_stats.compute_infer.ns > 0
