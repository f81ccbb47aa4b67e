"""Serve the pipeline and the stage flows as Prefect deployments.

    prefect server start --host 127.0.0.1              # terminal 1 (binds to loopback)
    export PREFECT_API_URL=http://127.0.0.1:4200/api
    python -m flows.deploy                             # terminal 2: serves every deployment
    prefect deployment run dnact_pipeline/dnact-pipeline -p preset=tiny -p workdir=runs/served

``--host`` of the server is 127.0.0.1 unless you pass another. For other machines, create a
work pool (``prefect work-pool create dnact --type process``), start workers there
(``prefect worker start --pool dnact``) and deploy with ``python -m flows.deploy --work-pool dnact``
(the code must be importable on the workers: install the project there too).
"""
from __future__ import annotations

import argparse
import sys

import dnact_rl  # noqa: F401  (process environment)


def deployments(preset: str = "tiny", workdir: str = "runs/served", by_module: bool = False):
    """RunnerDeployments of the pipeline and each stage flow, with default parameters.

    ``by_module``: entrypoints are module paths (``flows.dnact_pipeline.dnact_pipeline``), which a worker on any
    machine with the project installed imports; Prefect refuses file-path entrypoints for a work pool without
    an image or remote storage ("Either an image or remote storage location must be provided").
    """
    from prefect.types.entrypoint import EntrypointType

    from dnact_rl.pipeline import STAGES
    from flows.collect_demos import collect_demos_flow
    from flows.dnact_pipeline import dnact_pipeline
    from flows.evaluate import evaluate_flow
    from flows.extract_features import extract_features_flow
    from flows.pretrain import pretrain_flow
    from flows.train import train_flow

    base = {"preset": preset, "workdir": workdir}
    kind = {"entrypoint_type": EntrypointType.MODULE_PATH} if by_module else {}
    return [
        dnact_pipeline.to_deployment(name="dnact-pipeline", parameters=dict(base), tags=["dnact"],
                                     description=" → ".join(s.name for s in STAGES), **kind),
        collect_demos_flow.to_deployment(name="collect-demos", parameters=dict(base), tags=["dnact", "stage"], **kind),
        extract_features_flow.to_deployment(name="extract-features", parameters=dict(base), tags=["dnact", "stage"], **kind),
        pretrain_flow.to_deployment(name="pretrain", parameters=dict(base), tags=["dnact", "stage"], **kind),
        train_flow.to_deployment(name="train", parameters=dict(base), tags=["dnact", "stage"], **kind),
        evaluate_flow.to_deployment(name="evaluate", parameters=dict(base), tags=["dnact", "stage"], **kind),
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.deploy", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--workdir", default="runs/served")
    p.add_argument("--work-pool", default=None, help="deploy to this work pool (workers run the flows) instead of serving here")
    p.add_argument("--limit", type=int, default=1, help="concurrent runs served by this process")
    args = p.parse_args(argv)
    deps = deployments(args.preset, args.workdir, by_module=bool(args.work_pool))
    if args.work_pool:
        from prefect import deploy

        deploy(*deps, work_pool_name=args.work_pool, build=False, push=False, print_next_steps_message=False,
               ignore_warnings=True)
        sys.stdout.write(f"deployed {len(deps)} deployments to work pool {args.work_pool!r}\n")
        return 0
    from prefect import serve

    serve(*deps, limit=args.limit)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
