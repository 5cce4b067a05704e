"""CLI command modules; each registers its commands on the apps in flows/cli_app.py."""
