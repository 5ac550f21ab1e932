"""Developer tools: the build, the demo, scenes built in code. Not part of the extension's zip."""
