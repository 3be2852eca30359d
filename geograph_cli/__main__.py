from geograph_cli.cli.main import run

run()
