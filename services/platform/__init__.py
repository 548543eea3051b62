"""The base stage (mobile platform) as a device service: `<prefix>/base/cmd`, `base/state`, `base/events`."""
