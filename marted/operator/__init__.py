"""The command-center link: authenticated commands in, compact telemetry out, over UDP."""
