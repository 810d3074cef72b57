import sys

try:
    from .cli import main
except KeyboardInterrupt:  # Ctrl-C while JAX is still importing: nothing was written yet
    print("error: interrupted; nothing written", file=sys.stderr)
    sys.exit(130)

sys.exit(main())
