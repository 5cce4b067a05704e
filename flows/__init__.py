"""flows: Prefect @flows that read like a table of contents, and the ``circle`` CLI."""
