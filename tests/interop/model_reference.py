"""Python reference check for forward-kinematics models: a grpcio client uploads joint angles and
end-effector positions, trains an exact GP through ModelService with fixed hyperparameters,
predicts, and compares with scikit-learn's GaussianProcessRegressor given the same kernel
(optimizer=None) on the same standardized data: mean and standard deviation to 1e-8 relative.
Then it teaches a sparse model over one Learn stream, one sample per message as a control loop
does, and checks the versions and the persisted model. Prints 'model-reference: N passed, 0 failed'.
"""
import argparse
import time

import grpc
import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel

from mantra.v1 import dataset_pb2_grpc as pb_grpc
from mantra.v1 import model_pb2 as mpb
from mantra.v1 import model_pb2_grpc as mpb_grpc

from interop_common import Checks, array, fk, matrix, upload

check = Checks("model-reference")




def rel(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--server", required=True)
    args = parser.parse_args()
    channel = grpc.insecure_channel(args.server)
    datasets = pb_grpc.DatasetServiceStub(channel)
    models = mpb_grpc.ModelServiceStub(channel)

    rng = np.random.default_rng(5)
    n = 400
    q = rng.uniform(-1.2, 1.2, size=(n, 4))
    x = fk(q)
    cols = ["q1", "q2", "q3", "q4", "x", "y", "z"]
    ds = upload(datasets, "fk-reference", cols, np.hstack([q, x]), robot="arm4").id

    length_scales = [1.1, 0.9, 1.3, 1.6]
    signal_variance, noise_variance = 1.7, 1e-4
    hyper = mpb.Hyperparameters(
        length_scales=length_scales, signal_variance=signal_variance, noise_variance=noise_variance
    )
    info = models.Train(
        mpb.TrainModelRequest(dataset_ids=[ds], kind=mpb.MODEL_KIND_EXACT, hyperparameters=hyper)
    )
    check(info.id.startswith("gp_") and info.basis_vectors == n, "exact model trained on every row")
    check([c.name for c in info.inputs] == cols[:4], "inputs default to the joint positions")

    # scikit-learn on the same standardization (population std, like normalize_y).
    mu_q, sd_q = q.mean(axis=0), q.std(axis=0)
    kernel = ConstantKernel(signal_variance, "fixed") * RBF(length_scales, "fixed")
    gpr = GaussianProcessRegressor(
        kernel=kernel, alpha=noise_variance, optimizer=None, normalize_y=True
    )
    gpr.fit((q - mu_q) / sd_q, x)
    q_test = rng.uniform(-1.2, 1.2, size=(100, 4))
    mean_ref, std_ref = gpr.predict((q_test - mu_q) / sd_q, return_std=True)

    resp = models.Predict(mpb.PredictRequest(model_id=info.id, inputs=matrix(q_test)))
    mean, var = array(resp.mean), array(resp.variance)
    check(mean.shape == (100, 3) and var.shape == (100, 3), "predict returns rows × outputs")
    err_mean = rel(mean, mean_ref)
    err_std = rel(np.sqrt(var), std_ref)
    print(f"  mean vs scikit-learn: {err_mean:.2e} relative; std: {err_std:.2e}")
    check(err_mean < 1e-8, "mean equals scikit-learn's to 1e-8 relative")
    check(err_std < 1e-8, "standard deviation equals scikit-learn's to 1e-8 relative")
    truth_err = np.sqrt(np.mean((mean - fk(q_test)) ** 2))
    check(truth_err < 0.01, f"held-out RMSE {truth_err:.1e} m against the true kinematics")

    bad = None
    try:
        models.Predict(mpb.PredictRequest(model_id=info.id, inputs=matrix(np.zeros((2, 3)))))
    except grpc.RpcError as e:
        bad = e
    check(
        bad is not None
        and bad.code() == grpc.StatusCode.INVALID_ARGUMENT
        and bad.details().startswith("inputs: 3 columns, but the model has 4"),
        "a predict of the wrong width is INVALID_ARGUMENT naming inputs",
    )

    # A sparse model taught online over one stream, one sample per 500 Hz tick.
    sparse = models.Train(
        mpb.TrainModelRequest(
            dataset_ids=[ds], kind=mpb.MODEL_KIND_SOGP, capacity=100, hyperparameters=hyper
        )
    )
    q_online = rng.uniform(-1.2, 1.2, size=(300, 4))
    x_online = fk(q_online)

    def loop():
        for i in range(len(q_online)):
            yield mpb.LearnRequest(
                model_id=sparse.id if i == 0 else "",
                inputs=matrix(q_online[i : i + 1]),
                outputs=matrix(x_online[i : i + 1]),
                query=matrix(q_online[i : i + 1]),
                persist_every=100,
            )

    started = time.perf_counter()
    responses = list(models.Learn(loop()))
    elapsed = time.perf_counter() - started
    print(f"  Learn: {len(responses)} round trips in {elapsed * 1e3:.0f} ms (lockstep not enforced)")
    check(len(responses) == 300, "one response per Learn message")
    check([r.version for r in responses] == list(range(1, 301)), "the version counts samples")
    check(all(r.basis_vectors <= 100 for r in responses), "the budget holds")
    check(responses[150].persisted_version == 100, "the model is persisted every 100 samples")
    after = models.Get(mpb.GetModelRequest(id=sparse.id))
    check(after.version == 300 and after.samples_seen == n + 300, "the stream's end persisted it")
    final = models.Predict(mpb.PredictRequest(model_id=sparse.id, inputs=matrix(q_online[-1:])))
    last = array(responses[-1].mean)
    check(np.allclose(array(final.mean), last, rtol=1e-12, atol=0), "Predict answers from the persisted version")
    check.done()


if __name__ == "__main__":
    main()
