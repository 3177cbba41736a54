from datagen.cli import app

app(prog_name="datagen")
