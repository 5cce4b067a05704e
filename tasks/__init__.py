"""tasks: thin Prefect @task wrappers over circle_core. Paths in, paths out; no algorithm here."""
