import sys

try:
    from .cli import main
except KeyboardInterrupt:  # Ctrl+C while Python imports numpy, before main has handlers
    print("cancelled", file=sys.stderr)
    sys.exit(130)  # cli.EXIT_CANCELLED, which the import did not get to define

sys.exit(main())
