from prowam_cli.main import console

console()
