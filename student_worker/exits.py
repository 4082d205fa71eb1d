"""The exit statuses of `sopd student train`, and what an operator does about each (its `--help` epilog)."""

EXIT_OK, EXIT_USAGE, EXIT_TEACHER, EXIT_COLLAPSE, EXIT_SAVE, EXIT_SIGNAL = 0, 2, 3, 4, 5, 143

EXIT_CODES = f"""exit codes:
  {EXIT_OK}    done: every step ran; the last checkpoint is in OUT
  {EXIT_USAGE}    usage: a wrong flag, config, data file or checkpoint (none in OUT passes its manifest);
       an OUT that already holds a run, without --resume or --overwrite; a teacher that cannot score this
       student (tokenizer, vocabulary, limits); or a teacher that refused a request (a 4xx:
       invalid_answer_token, too_long, unauthorized, a bad request) or sent replies that do not
       match the answers. Mid-run, a checkpoint of the last completed step is written first and
       the teacher's message is shown: fix the cause, then --resume OUT
  {EXIT_TEACHER}    teacher unreachable: no replica answered within --teacher-deadline seconds; mid-run,
       a checkpoint of the last completed step is written: --resume OUT once the teacher is back
  {EXIT_COLLAPSE}    --collapse-guard stop: the rollouts degenerated for several steps in a row; a
       checkpoint is written
  {EXIT_SAVE}    a checkpoint could not be written (disk full, a lost mount): the run stops at once; the
       previous checkpoint is intact and `latest` names it. Free the space, then --resume OUT
  {EXIT_SIGNAL}  SIGTERM or a first Ctrl-C: the current step finished and a checkpoint is written"""
"""The `--help` epilog of `sopd student train`: every exit code and what to do about it."""
