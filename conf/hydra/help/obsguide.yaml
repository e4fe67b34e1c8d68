# `--help` of every entry point: what obsguide is, then Hydra's lists of groups and keys.
app_name: ${hydra.job.name}
header: |
  obsguide: guided image-to-3D sampling that obeys the geometry you measured.
  Any key below is an override (key=value); add -m at the end to sweep comma-separated values.
  The entry points and what they write: README.md; each component's settings: docs/.
footer: |
  Powered by Hydra (https://hydra.cc); --hydra-help lists Hydra's own flags.
template: |
  ${hydra.help.header}
  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  $APP_CONFIG_GROUPS

  == Config ==
  Override anything in the config (foo.bar=value)

  $CONFIG

  ${hydra.help.footer}
