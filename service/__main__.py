"""`python -m service [--host H] [--port P] [--data-dir D] [--workers N]`."""

from __future__ import annotations

import argparse

from service.main import serve


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m service", description="Run the probebake service.")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    serve(args.host, args.port, args.data_dir, args.workers)


if __name__ == "__main__":
    main()
