from hil_bench.cli import main

if __name__ == "__main__":  # not when a worker process (Dask, multiprocessing) imports it
    raise SystemExit(main())
