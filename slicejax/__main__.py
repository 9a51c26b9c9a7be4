from slicejax.cli import run

run()
