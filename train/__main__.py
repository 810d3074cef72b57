import sys

try:
    from ._cli import main
except KeyboardInterrupt:  # Ctrl-C while JAX is still importing: nothing was written yet
    print("python -m train: error: interrupted before the first step; nothing saved", file=sys.stderr)
    sys.exit(130)

sys.exit(main())
