"""Live bus tools from the topic registry: `swab topics`, `swab echo`, `swab hz`, `swab call` (typer app `cli.app`)."""
