"""infra: deployment, services (Prefect server, MLflow server, Dask), environment defaults and the
tracking adapter. The only layer besides tasks/flows that knows the orchestrator and the tracker."""
