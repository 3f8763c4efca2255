"""LCM log replay: read (and diagnose) a log, summarise, republish, re-check the policy, plot, export,
drive the twin.  The CLI is ``eat-deploy replay`` (eat_deploy/commands/replay.py); docs/replay.md."""
