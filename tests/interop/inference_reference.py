"""The Open Inference Protocol from a stock client: tritonclient (PyPI) drives mantra as it would
drive a Triton server.

Trains an exact and a sparse GP and fits an alignment through mantra's own stubs, then, with
tritonclient.grpc only: is_server_live / is_server_ready, get_server_metadata,
get_model_repository_index, get_model_metadata, is_model_ready, and infer with InferInput from
numpy arrays (FP64 and FP32), each checked against ModelService.Predict or
AlignmentService.Transform to 1e-12; requested outputs, request parameters and ids; and the
error cases (unknown model, wrong datatype, wrong shape, old version, unknown output), each with
its status code and the tensor or field named. Prints 'inference-reference: N passed, 0 failed'.
"""
import argparse

import grpc
import numpy as np
import tritonclient.grpc as triton
import tritonclient.http as triton_http
from tritonclient.utils import InferenceServerException

from interop_common import Checks, array, fk, matrix, upload
from mantra.v1 import alignment_pb2 as apb
from mantra.v1 import alignment_pb2_grpc as apb_grpc
from mantra.v1 import dataset_pb2_grpc as pb_grpc
from mantra.v1 import model_pb2 as mpb
from mantra.v1 import model_pb2_grpc as mpb_grpc

check = Checks("inference-reference")
TOL = 1e-12




def rel(a, b):
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def infer_input(name, values, datatype="FP64"):
    tensor = triton.InferInput(name, list(values.shape), datatype)
    tensor.set_data_from_numpy(values.astype(np.float64 if datatype == "FP64" else np.float32))
    return tensor


def refused(call, code, text, what):
    try:
        call()
    except InferenceServerException as e:
        check(e.status() == f"StatusCode.{code}", f"{what}: {code} (got {e.status()})")
        check(text in e.message(), f"{what}: the message names {text!r} ({e.message()})")
        return
    check(False, f"{what}: refused")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--server", required=True)
    parser.add_argument("--rest", help="HOST:PORT of the REST binding (--http-addr)")
    args = parser.parse_args()
    channel = grpc.insecure_channel(args.server)
    datasets = pb_grpc.DatasetServiceStub(channel)
    models = mpb_grpc.ModelServiceStub(channel)
    alignments = apb_grpc.AlignmentServiceStub(channel)

    rng = np.random.default_rng(17)
    q = rng.uniform(-1.2, 1.2, size=(300, 4))
    x = fk(q)
    inputs, outputs = ["q1", "q2", "q3", "q4"], ["x", "y", "z"]
    ds = upload(datasets, "oip-arm", inputs + outputs, np.hstack([q, x]))
    selection = lambda names: apb.ColumnSelection(entries=names)  # noqa: E731
    hyper = mpb.Hyperparameters(length_scales=[1.0, 1.0, 1.2, 1.4], signal_variance=0.5, noise_variance=1e-4)
    trained = {}
    for kind, name, capacity in [(mpb.MODEL_KIND_EXACT, "oip-exact", None), (mpb.MODEL_KIND_SOGP, "oip-sparse", 150)]:
        trained[name] = models.Train(
            mpb.TrainModelRequest(
                dataset_ids=[ds.id],
                kind=kind,
                name=name,
                inputs=selection(inputs),
                outputs=selection(outputs),
                hyperparameters=hyper,
                capacity=capacity,
            )
        )
    # A target "robot" for an alignment: the source columns mixed linearly, plus noise.
    mix = rng.normal(size=(4, 3))
    target = q @ mix + 0.01 * rng.normal(size=(300, 3))
    tds = upload(datasets, "oip-target", ["t1", "t2", "t3"], target)
    fitted = alignments.Fit(
        apb.FitAlignmentRequest(
            source_dataset_id=ds.id,
            target_dataset_id=tds.id,
            source_columns=selection(inputs),
            method=apb.ALIGNMENT_METHOD_DIRECT,
            latent_dim=3,
        )
    )

    client = triton.InferenceServerClient(url=args.server)
    check(client.is_server_live(), "is_server_live")
    check(client.is_server_ready(), "is_server_ready")
    meta = client.get_server_metadata()
    check(meta.name == "mantra" and "model_repository" in meta.extensions, f"server metadata: {meta.name}")
    index = client.get_model_repository_index()
    listed = {(m.name, m.version, m.state) for m in index.models}
    # The server is shared with the other interop checks, so their models are listed too.
    check(
        {("oip-exact", "0", "READY"), ("oip-sparse", "0", "READY"), (fitted.id, "1", "READY")} <= listed,
        f"repository index: {sorted(listed)}",
    )
    check(client.is_model_ready("oip-exact"), "is_model_ready by name")
    check(not client.is_model_ready("nobody"), "is_model_ready of an unknown model is False")
    check(client.is_model_ready(trained["oip-sparse"].id, "0"), "is_model_ready by id and version")
    md = client.get_model_metadata("oip-exact")
    check(md.platform == "mantra_gp_exact" and list(md.versions) == ["0"], f"model metadata: {md.platform}")
    check(
        [(t.name, t.datatype, list(t.shape)) for t in md.inputs] == [("q", "FP64", [-1, 4])],
        "metadata input q [-1, 4]",
    )
    check(
        [(t.name, list(t.shape)) for t in md.outputs]
        == [("mean", [-1, 3]), ("variance", [-1, 3]), ("jacobian", [-1, 3, 4])],
        "metadata outputs mean, variance, jacobian",
    )
    md_json = client.get_model_metadata("oip-exact", as_json=True)
    check(md_json["name"] == "oip-exact", "metadata as JSON")

    query = rng.uniform(-1.0, 1.0, size=(6, 4))
    for name, info in trained.items():
        reference = models.Predict(mpb.PredictRequest(model_id=info.id, inputs=matrix(query), jacobian=True))
        result = client.infer(name, [infer_input("q", query)], request_id="r-7")
        response = result.get_response()
        check(response.id == "r-7" and response.model_version == "0", f"{name}: id and version echoed")
        check(rel(result.as_numpy("mean"), array(reference.mean)) <= TOL, f"{name}: FP64 mean = Predict")
        check(
            rel(result.as_numpy("variance"), array(reference.variance)) <= TOL,
            f"{name}: FP64 variance = Predict",
        )
        jac = result.as_numpy("jacobian")
        check(jac.shape == (6, 3, 4), f"{name}: jacobian shape {jac.shape}")
        check(rel(jac.reshape(6, 12), array(reference.jacobian)) <= TOL, f"{name}: jacobian = Predict")
        # FP32 in: widened on the server, so equal to Predict on the f32-rounded rows.
        rounded = query.astype(np.float32).astype(np.float64)
        reference32 = models.Predict(mpb.PredictRequest(model_id=info.id, inputs=matrix(rounded)))
        result = client.infer(name, [infer_input("q", query, "FP32")], outputs=[triton.InferRequestedOutput("mean")])
        check(result.as_numpy("variance") is None, f"{name}: only the requested output")
        check(rel(result.as_numpy("mean"), array(reference32.mean)) <= TOL, f"{name}: FP32 mean = Predict")
        noisy = models.Predict(mpb.PredictRequest(model_id=info.id, inputs=matrix(query), include_noise=True))
        result = client.infer(
            name,
            [infer_input("q", query)],
            outputs=[triton.InferRequestedOutput("variance")],
            parameters={"include_noise": True},
        )
        check(rel(result.as_numpy("variance"), array(noisy.variance)) <= TOL, f"{name}: include_noise")

    rows = q[:9]
    reference = np.concatenate(
        [
            np.frombuffer(m.data, dtype="<f8")
            for m in alignments.Transform(apb.TransformRequest(alignment_id=fitted.id, rows=matrix(rows)))
        ]
    ).reshape(9, 3)
    result = client.infer(fitted.id, [infer_input("source", rows)])
    check(rel(result.as_numpy("target"), reference) <= TOL, "alignment: target = Transform")
    back = target[:5]
    reference = np.concatenate(
        [
            np.frombuffer(m.data, dtype="<f8")
            for m in alignments.Transform(
                apb.TransformRequest(alignment_id=fitted.id, rows=matrix(back), inverse=True)
            )
        ]
    ).reshape(5, 4)
    result = client.infer(fitted.id, [infer_input("target", back)], parameters={"inverse": True})
    check(rel(result.as_numpy("source"), reference) <= TOL, "alignment inverse: source = Transform inverse")

    refused(lambda: client.infer("nobody", [infer_input("q", query)]), "NOT_FOUND", "nobody", "unknown model")
    refused(lambda: client.get_model_metadata("nobody"), "NOT_FOUND", "nobody", "metadata of an unknown model")
    bad_type = triton.InferInput("q", [6, 4], "INT32")
    bad_type.set_data_from_numpy(np.zeros((6, 4), dtype=np.int32))
    refused(lambda: client.infer("oip-exact", [bad_type]), "INVALID_ARGUMENT", "inputs[q].datatype", "INT32 input")
    refused(
        lambda: client.infer("oip-exact", [infer_input("q", query[:, :3])]),
        "INVALID_ARGUMENT",
        "inputs[q].shape",
        "three columns for four",
    )
    refused(
        lambda: client.infer("oip-exact", [infer_input("q", query[0])]),
        "INVALID_ARGUMENT",
        "inputs[q].shape",
        "a 1-D input",
    )
    refused(
        lambda: client.infer("oip-exact", [infer_input("joints", query)]),
        "INVALID_ARGUMENT",
        "inputs[joints].name",
        "an unknown input name",
    )
    refused(
        lambda: client.infer("oip-exact", [infer_input("q", query)], model_version="3"),
        "NOT_FOUND",
        "the current version is 0",
        "a version the model is not at",
    )
    refused(
        lambda: client.infer(
            "oip-exact", [infer_input("q", query)], outputs=[triton.InferRequestedOutput("torque")]
        ),
        "INVALID_ARGUMENT",
        "outputs[torque]",
        "an unknown output",
    )
    refused(lambda: client.get_model_config("oip-exact"), "UNIMPLEMENTED", "", "ModelConfig is not served")
    client.close()
    if args.rest:
        rest_checks(args.rest, models, trained, query)
    check.done()


def rest_checks(address, models, trained, query):
    """The REST binding from tritonclient.http, with JSON tensors (binary_data=False)."""
    client = triton_http.InferenceServerClient(url=address)
    check(client.is_server_live() and client.is_server_ready(), "REST: live and ready")
    check(client.get_server_metadata()["name"] == "mantra", "REST: server metadata")
    index = {m["name"] for m in client.get_model_repository_index()}
    check({"oip-exact", "oip-sparse"} <= index, f"REST: repository index {sorted(index)}")
    check(client.is_model_ready("oip-exact"), "REST: is_model_ready")
    check(not client.is_model_ready("nobody"), "REST: is_model_ready of an unknown model is False")
    md = client.get_model_metadata("oip-sparse")
    check(md["inputs"][0]["shape"] == [-1, 4] and md["platform"] == "mantra_gp_sogp", "REST: metadata")
    for name, info in trained.items():
        reference = models.Predict(mpb.PredictRequest(model_id=info.id, inputs=matrix(query), jacobian=True))
        tensor = triton_http.InferInput("q", list(query.shape), "FP64")
        tensor.set_data_from_numpy(query, binary_data=False)
        result = client.infer(
            name,
            [tensor],
            outputs=[triton_http.InferRequestedOutput(o, binary_data=False) for o in ["mean", "jacobian"]],
            request_id="rest-1",
        )
        check(rel(result.as_numpy("mean"), array(reference.mean)) <= TOL, f"REST {name}: mean = Predict")
        check(
            rel(result.as_numpy("jacobian").reshape(len(query), 12), array(reference.jacobian)) <= TOL,
            f"REST {name}: jacobian = Predict",
        )
        check(result.get_response()["id"] == "rest-1", f"REST {name}: id echoed")
    try:
        client.infer("nobody", [tensor])
        check(False, "REST: an unknown model is refused")
    except InferenceServerException as e:
        check("model nobody not found" in e.message(), f"REST: unknown model ({e.message()})")
    binary = triton_http.InferInput("q", list(query.shape), "FP64")
    binary.set_data_from_numpy(query, binary_data=True)
    try:
        client.infer("oip-exact", [binary])
        check(False, "REST: binary tensors are refused")
    except InferenceServerException as e:
        check("binary" in e.message(), f"REST: binary tensors refused clearly ({e.message()})")
    client.close()


if __name__ == "__main__":
    main()
