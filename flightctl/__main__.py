from flightctl.cli import app

app()
