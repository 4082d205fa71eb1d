"""`sopd student train`: distil a frozen remote teacher into a student, on the student's own samples.

One recipe, setup -> train -> cleanup, the same under `python` and `torchrun`:

    sopd student train --teacher http://t1:8000,http://t2:8000 --model Qwen2.5-VL-3B \\
        --data train.jsonl --out runs/sopd [--config run.yaml] [--method sopd] [--max-steps N]
    torchrun --nproc-per-node 8 -m student_worker.train --teacher ... --model ... --data ... --out ...
    sopd student train --teacher local:TEACHER_DIR ...   # the teacher engine in this process (no HTTP)

One optimizer step = `grad_accum` micro-batches; a micro-batch is `batch_size` prompts per rank:

1. rollouts: n answers per prompt from the current student (sft/kd: the reference answer);
2. the teacher requests go out (one per prompt, all in flight on a thread pool), while
3. the student runs its own forward on prompt + answers (with `--pipeline`, the default, steps
   1-2 of micro-batch i+1 run on a worker thread during 3-5 of micro-batch i; with
   `--async-rollouts 1`, the next step's 1-2 run during this step, one step off-policy: pipeline.py);
4. join the teacher replies (the client retries while the teacher is away; the step waits, it is
   never skipped); the objective (`loss/objective.py`): the divergence summed over the selected
   tokens, the positions left out at weight w, the SFT anchor on labelled records' references;
5. backward of that *sum*; after the last micro-batch the gradients are divided once by the
   normaliser (`loss.normalizer`) of the global counts (all ranks, all micro-batches), so the step
   is exactly the step of one process on the global batch. DDP and FSDP average gradients over
   ranks, which the loss undoes by multiplying by world_size;
6. clip, AdamW, LR schedule; metrics (the tau in use, the selected fraction, the rollouts'
   health); the collapse guard; checkpoint every `save_every` steps and on SIGTERM.

Exit codes (also in `--help`): see `EXIT_CODES`.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

from protocol.client import TeacherUnavailable
from protocol.errors import SopdError
from models.special_tokens import forbidden_answer_ids
from student_worker import checkpoint, run_folder, teacher, tracking
from student_worker import distributed as dist_utils
from student_worker.config import SELF_TEACHER, ConfigError, TrainConfig, from_args, launch_command
from student_worker.collapse import CollapseGuard, RolloutStats, rollout_sums, sampled_nll
from student_worker.exits import EXIT_CODES, EXIT_COLLAPSE, EXIT_OK, EXIT_SAVE, EXIT_SIGNAL, EXIT_TEACHER, EXIT_USAGE  # noqa: F401 (re-exported)
from student_worker.data import DataError, ShardedBatches, load_records, require_references
from student_worker.heldout import HeldOut
from student_worker.loss import METHODS, Objective, sft_loss
from student_worker.metrics import MetricsLogger, NullLogger, StepTotals, plot_curves
from student_worker.pipeline import RolloutAhead
from student_worker.rollout_engine import HFEngine, build_engine, onpolicy_gap
from student_worker.rollout import (
    MicroBatch,
    PromptPrefetch,
    SamplingConfig,
    answer_logits,
    build_answer_batch,
    generate,
    is_vision_processor,
    reference_answer,
    rollout_seed,
    tokenizer_of,
)
from models.sampling import mix_seed
from student_worker.speculative import speculative_generate
from student_worker.student import build_optimizer, clip_grad_norm, eos_and_pad, load_student, lr_factor, no_sync, set_cpu_threads, unsharded, wrap_student
from student_worker.teacher import AttachError, StepAborted, TeacherScorer


# ---------------------------------------------------------------------------------------------
# The recipe
# ---------------------------------------------------------------------------------------------


class Recipe:
    """One training job: `setup()` (numbered steps), `train()` (the loop), `cleanup()` (always)."""

    def __init__(self, cfg: TrainConfig, command: list[str] | None = None, overwrite: bool = False):
        self.cfg = cfg
        self.command = command
        self.overwrite = overwrite
        self.out = Path(cfg.out)
        self.dist = dist_utils.info()
        self.stop_requested = False
        self.scorer: TeacherScorer | None = None  # None: a method without a teacher (sft)
        self.prompts: PromptPrefetch | None = None  # set with the processor (setup 3)
        self.ahead = RolloutAhead(pipeline=False)  # --pipeline, --async-rollouts: set with the student (setup 5)
        self.engine = HFEngine()  # --rollout-engine: set with the student (setup 5)
        self.log = NullLogger()
        self._old_handlers: dict = {}
        self.threads_before: int | None = None  # torch's thread count before setup, given back at cleanup

    # =========================================================================================
    # setup
    # =========================================================================================

    def setup(self) -> None:
        """Each step fails fast, with a message saying what to fix, before the costlier next one:

        1. the trackers' packages (`--report-to`), then ranks, devices, seeds; the checkpoint to
           resume from (verified) and the run folder (`run_folder.prepare`: a folder holding
           another run refuses, --overwrite clears it);
        2. data (a bad file fails before any model loads);
        3. the student's processor (the tokenizer the attach check compares);
        4. the teacher: connect and attach check (and the teacher store's), before the student's weights load;
        5. the student, its DDP/FSDP wrapper and its sampling settings; the references the store holds;
        6. the loss;
        7. optimizer and LR schedule;
        8. the resumed state, when resuming;
        9. the held-out evaluation, the metrics log and the signal handlers.
        """
        tracking.require(self.cfg.trackers)
        self._setup_distributed()
        self._setup_data()
        self._setup_processor()
        self._attach_teacher()
        self._setup_student()
        self._check_store()
        self._setup_loss()
        self._setup_optimizer()
        self._resume()
        self._setup_logging()

    def _setup_distributed(self) -> None:
        cfg = self.cfg
        self.dist = dist_utils.init(cfg.device, timeout_s=max(1800.0, 2 * cfg.teacher_deadline))
        self.device = self.dist.device
        if self.device.type == "cpu":  # split the cores with the local ranks and a teacher served here
            self.threads_before = set_cpu_threads(cfg)
        # the same seed on every rank, so LoRA init agrees across ranks
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        self.ckpt = run_folder.resume_point(cfg.resume, cfg.out)
        run_folder.prepare(self.out, resume=cfg.resume, ckpt=self.ckpt, overwrite=self.overwrite)
        self.fsdp = cfg.parallel == "fsdp" and self.dist.is_distributed

    def _setup_data(self) -> None:
        cfg = self.cfg
        self.records = load_records(cfg.data)
        self.batches = ShardedBatches(len(self.records), cfg.batch_size, self.dist.world_size, self.dist.rank, cfg.seed)
        self.eval_records = load_records(cfg.eval_data, limit=cfg.eval_max_records) if cfg.eval_data else []
        if not cfg.on_policy:
            require_references(self.records, f"--method {cfg.method} trains on the dataset's answers")
        if METHODS[cfg.method].privileged:
            require_references(self.records + self.eval_records, f"--method {cfg.method}'s teacher reads each record's reference answer")
        if cfg.eval_answers == "reference" or (cfg.eval_answers == "auto" and not cfg.on_policy):
            require_references(self.eval_records, "the held-out divergence is taken on the reference answers")
        steps_per_epoch = self.batches.batches_per_epoch // cfg.grad_accum
        if cfg.max_steps is None and steps_per_epoch == 0:
            raise DataError(f"one epoch has {self.batches.batches_per_epoch} global batches, fewer than grad_accum={cfg.grad_accum}")
        self.total_steps = cfg.max_steps or cfg.epochs * steps_per_epoch
        self.needs_images = any(r.images for r in self.records + self.eval_records)

    def _setup_processor(self) -> None:
        from models.loading import load_processor, model_info

        self.processor = load_processor(self.cfg.model)
        self.prompts = PromptPrefetch(self.records, self.processor)
        self.tokenizer = tokenizer_of(self.processor)
        if self.needs_images and not is_vision_processor(self.processor):
            raise DataError(f"the data has images but the student {self.cfg.model} is text-only")
        self.student_rows = model_info(self.cfg.model)["vocab_size"]

    def _attach_teacher(self) -> None:
        """The teacher's scorer, which keeps one request per prompt in flight; sets the ids the
        student must never sample (none for methods without a teacher)."""
        cfg = self.cfg
        self.suppress: set[int] = set()
        if not METHODS[cfg.method].needs_teacher or cfg.teacher == SELF_TEACHER:  # self: set with the student (step 5)
            return
        client = info = attachment = store = None
        if cfg.teacher:
            client, info, attachment = teacher.attach(cfg, self.device, self.tokenizer, student_rows=self.student_rows,
                                                      needs_images=self.needs_images)
        if cfg.teacher_store:  # checked against the attached teacher, or on its own without one
            try:
                store, alone = teacher.attach_store(cfg, info, self.tokenizer, student_rows=self.student_rows,
                                                    needs_images=self.needs_images)
            except AttachError:
                if client is not None:
                    client.close()
                raise
            attachment = attachment or alone
        if attachment.warning:
            dist_utils.print0(attachment.warning)
        self.suppress = set(attachment.suppress)
        self.scorer = TeacherScorer(client, cfg, stopping=lambda: self.stop_requested, store=store)
        if info is not None:
            dist_utils.print0(f"teacher {info.model} ({info.model_type}, {info.device}) at {', '.join(client.endpoints)}")

    def _check_store(self) -> None:
        """With --teacher-store: how many references it holds; without a live teacher, every one
        this run trains (and evaluates) on, or it stops here, before the first step."""
        if self.scorer is None or getattr(self.scorer, "store", None) is None:
            return
        store, alone = self.scorer.store, self.scorer.client is None
        held, missing = teacher.store_coverage(self.scorer, self.records + (self.eval_records if alone else []),
                                               self.tokenizer, self.eos_ids[0])
        if alone and missing:
            raise DataError(f"{len(missing)} reference answers have no reply in the teacher store {store.root} (the first: "
                            f"{missing[0].source}), and no live teacher was given: fill the store for this data "
                            "(sopd teacher score-store --data ...), or give --teacher")
        dist_utils.print0(f"teacher store {store.root}: {held} of {held + len(missing)} reference answers held "
                          f"({store.bytes / 1e6:.1f} MB); " + ("no live teacher" if alone else "the live teacher scores the rest and the student's own samples"))

    def _setup_student(self) -> None:
        cfg = self.cfg
        self.hf = load_student(cfg, self.ckpt, self.device)
        self.model = wrap_student(self.hf, cfg, self.dist, fsdp=self.fsdp, has_text_only_records=any(not r.images for r in self.records))
        self.ahead = RolloutAhead.for_run(cfg, self.hf, fsdp=self.fsdp, say=dist_utils.print0)
        self.params = [p for p in self.hf.parameters() if p.requires_grad]
        n_train = sum(p.numel() for p in self.params)
        dist_utils.print0(f"student {cfg.model}: {n_train:,} trainable parameters; {self.dist.world_size} rank(s) on {self.device}"
                          + (" (FSDP)" if self.fsdp else ""))
        self.eos_ids, self.pad_id = eos_and_pad(self.hf, self.tokenizer)
        self.sampling = SamplingConfig(
            n=cfg.samples_per_prompt, temperature=cfg.sample_temperature, top_p=cfg.top_p,
            max_new_tokens=cfg.max_new_tokens, eos_ids=self.eos_ids, pad_id=self.pad_id,
            suppress_ids=tuple(sorted(self.suppress | set(forbidden_answer_ids(self.tokenizer)))), synced_gpus=self.fsdp,
        )
        if cfg.on_policy:  # vllm: built here, once the weights it starts from are loaded (a resume's, LoRA's)
            self.engine = build_engine(cfg, hf=self.hf, processor=self.processor, sampling=self.sampling, device=self.device)
        if cfg.teacher == SELF_TEACHER:  # OPSD: the student, given the reference answer, is its own teacher
            self.scorer = teacher.SelfScorer(self.hf, self.processor, cfg, pad_id=self.pad_id, device=self.device, autocast=self.autocast)

    def _setup_loss(self) -> None:
        """The objective of the method (sft: `sft_loss`; a sum, divided once per step) and the
        collapse guard over the rollouts of on-policy methods."""
        cfg = self.cfg
        self.objective = Objective(cfg)
        self.guard = CollapseGuard() if cfg.on_policy and cfg.collapse_guard != "off" else None

    def _setup_optimizer(self) -> None:
        self.optimizer, self.scheduler = build_optimizer(self.params, self.cfg, self.total_steps)

    def _resume(self) -> None:
        cfg = self.cfg
        # Per-rank streams from here on (dropout, if any; rollouts are seeded per prompt); a
        # resumed run gets its streams back from the checkpoint instead.
        torch.manual_seed(cfg.seed + 1000 * self.dist.rank)
        self.step = 0
        if self.ckpt is None:
            return
        state = checkpoint.load_training_state(self.ckpt, model=self.hf, optimizer=self.optimizer,
                                               scheduler=self.scheduler, fsdp=self.fsdp)
        self.step = int(state["step"])
        self.batches.load_state_dict(state["data"])
        self.objective.load_state_dict(state.get("objective"))
        if self.guard is not None and state.get("guard"):
            self.guard.load_state_dict(state["guard"])
        # The lr of the next step, from this run's schedule (a resume may change max_steps;
        # unchanged, this is the very value the scheduler stored).
        for group, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs):
            group["lr"] = base * lr_factor(self.step, self.total_steps, cfg.warmup, cfg.schedule, cfg.min_lr_ratio)
        dist_utils.print0(f"resumed from {self.ckpt} at step {self.step}")

    def _setup_logging(self) -> None:
        if self.dist.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            self.log = MetricsLogger(self.out / "metrics.jsonl", total_steps=self.total_steps, start_step=self.step,
                                     progress=self.cfg.progress,
                                     trackers=tracking.Trackers(self.cfg, self.out, start_step=self.step))
        self.heldout = None
        if self.eval_records:
            self.heldout = HeldOut(self.eval_records, cfg=self.cfg, dist=self.dist, hf=self.hf, model=self.model,
                                   processor=self.processor, sampling=self.sampling, device=self.device, fsdp=self.fsdp,
                                   autocast=self.autocast, scorer=self.scorer, objective=self.objective, out=self.out,
                                   resumed=self.ckpt is not None)
        self._install_signal_handlers()

    def _install_signal_handlers(self) -> None:
        def handler(signum, frame):
            if self.stop_requested:  # a second signal: stop now
                raise KeyboardInterrupt
            self.stop_requested = True
            self.log.write(f"signal {signum}: finishing step {self.step + 1}, then writing a checkpoint")

        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old_handlers[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread (e.g. an embedding application): no handler
                pass

    # =========================================================================================
    # train
    # =========================================================================================

    def train(self) -> int:
        cfg = self.cfg
        try:
            if self.heldout is not None and self.step == 0:
                self.log.log(self.heldout.measure(self.step))
            while self.step < self.total_steps:
                position, rng = self.ahead.position(self.batches), checkpoint.rng_state()
                try:
                    stats = self._train_step()
                except StepAborted:
                    # Nothing of the failed step is kept: rewind the data position and RNG, so
                    # the checkpoint is exactly the state after the last completed step.
                    self.batches.load_state_dict(position)
                    checkpoint.set_rng_state(rng)
                    self.optimizer.zero_grad(set_to_none=True)
                    raise
                self.step += 1
                if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                    self.log.log({"kind": "train", "step": self.step, **stats})
                if stats["stop"]:
                    path = self._save()
                    self.log.write(f"stopped by signal after step {self.step}; checkpoint {path}; resume with --resume {self.out}")
                    return EXIT_SIGNAL
                if stats["collapsed"] and cfg.collapse_guard == "stop":
                    path = self._save()
                    self._error(f"stopping: the rollouts have degenerated for {self.guard.patience} steps "
                                f"({'; '.join(stats['collapse'])}); checkpoint of step {self.step} in {path}. "
                                "Lower the lr, raise --unselected-weight or --sft-weight, or resume from an earlier checkpoint")
                    return EXIT_COLLAPSE
                if cfg.save_every and self.step % cfg.save_every == 0 and self.step < self.total_steps:
                    self._save()
                if self.heldout is not None and cfg.eval_every and self.step % cfg.eval_every == 0 and self.step < self.total_steps:
                    self.log.log(self.heldout.measure(self.step))
            if self.heldout is not None:
                self.log.log(self.heldout.measure(self.step))
        except StepAborted as e:
            path = self._save()
            if e.reason == "signal":
                self.log.write(f"stopped by signal before step {self.step + 1}; checkpoint {path}; resume with --resume {self.out}")
                return EXIT_SIGNAL
            if e.reason == "unreachable":
                self._error(f"stopping: {e.message}\ncheckpoint of step {self.step} written to {path}; "
                            f"resume with --resume {self.out} once the teacher is back")
                return EXIT_TEACHER
            self._error(f"stopping: the teacher refused this run's requests: {e.message}\ncheckpoint of step {self.step} "
                        f"written to {path}; fix the cause (flags, data, token, versions), then resume with --resume {self.out}")
            return EXIT_USAGE
        path = self._save()
        self.log.write(f"done: {self.step} steps; checkpoint {path}")
        return EXIT_OK

    def _train_step(self) -> dict:
        """One optimizer step over grad_accum micro-batches; returns the step's global metrics."""
        cfg, world = self.cfg, self.dist.world_size
        t0, cpu0 = time.perf_counter(), time.process_time()
        self.objective.begin_step()

        def rollout(totals: StepTotals) -> tuple[int, MicroBatch]:
            # 1. rollouts (or the reference answers); 2. their teacher requests in flight. On the
            #    rollout thread with --pipeline / --async-rollouts 1 (pipeline.py); writes only
            #    the rollout's fields of its step's `totals`.
            epoch, indices = self.batches.next()
            mb = self._rollout(epoch, indices, totals, upcoming=self.batches.peek())
            if self.scorer is not None:
                self.scorer.submit(mb, self.records)
            return epoch, mb

        # No rollouts ahead of the last step, nor of one a checkpoint follows (a resumed run makes its own)
        ahead = self.step + 1 < self.total_steps and not (cfg.save_every and (self.step + 1) % cfg.save_every == 0)
        with self.ahead.step(rollout, cfg.grad_accum, StepTotals, batches=self.batches, ahead=ahead) as micro_batches:
            totals = micro_batches.totals
            for micro, (epoch, mb) in enumerate(micro_batches):
                self._train_micro_batch(mb, totals, last=micro == cfg.grad_accum - 1)

        # 5b. one all-reduce of every count and sum (and the stop flag), then divide once
        *summed, stop = dist_utils.all_reduce(totals.as_list() + [float(self.stop_requested)])
        g = StepTotals(*summed)
        count = self.objective.count(g.weighted_count, g.n_tokens, g.anchor_count)
        tau = self.objective.tau  # the one this step selected with; end_step moves it for the next
        self.objective.end_step()
        for p in self.params:
            if p.grad is not None:
                p.grad.div_(count)

        # 6. clip, step, schedule
        grad_norm = clip_grad_norm(self.params, cfg.max_grad_norm)
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        # 6b. the new weights into the rollout engine (vllm), so the next rollouts are on-policy
        sync_ms = self.engine.sync(self.hf, self.step + 1)

        stats = g.report(count=count, world_size=world, elapsed_s=time.perf_counter() - t0, has_teacher=self.scorer is not None,
                         cpu_s=time.process_time() - cpu0)
        stats["tau"] = tau
        if self.engine.name != "hf":
            stats["sync_ms"] = sync_ms
        # 7. the collapse guard, on the global rollout statistics (every rank decides alike)
        reasons, collapsed = self._watch(g)
        return {"epoch": epoch, **stats, "lr": lr, "grad_norm": grad_norm, "collapse": reasons,
                "collapsed": collapsed, "stop": stop > 0}

    def _train_micro_batch(self, mb: MicroBatch, totals: StepTotals, *, last: bool) -> None:
        """Steps 3-5 of one micro-batch whose teacher requests are in flight: forward, join, loss, backward."""
        world = self.dist.world_size
        # Gradients are reduced across ranks only on the last micro-batch.
        sync = contextlib.nullcontext() if last or not self.dist.is_distributed else no_sync(self.model)
        with sync:
            # 3. while the student computes its own logits (rollouts, then the SFT anchor's
            #    reference rows, in one forward)
            batch = build_answer_batch(mb.prompts + mb.ref_prompts, mb.answers + mb.refs, self.pad_id, self.device)
            with self.autocast():
                logits = answer_logits(self.model, batch)
            n_roll = sum(len(a) for answers in mb.answers for a in answers)
            n_answers = sum(len(answers) for answers in mb.answers)
            if mb.engine_logprobs:
                onpolicy_gap(mb, logits, batch.targets, self.sampling, totals, is_cap=self.cfg.rollout_is_cap)
            # 4. join the teacher, then the summed per-token divergence
            try:
                targets = self.scorer.join(mb, totals) if self.scorer is not None else None
            except StepAborted:
                # Every rank aborts together: close the forward with a zero backward, so
                # DDP/FSDP are not left waiting for gradients when the checkpoint is written.
                (logits.sum() * 0.0).backward()
                raise
            if targets is None:
                result = sft_loss(logits, batch.targets)
                loss_sum = result.loss_sum
            else:
                # the mask is for the student's own samples: a reference answer counts whole
                is_ref = [not s for s, answers in zip(mb.sampled, mb.answers) for _ in answers] if self.cfg.on_policy else None
                result = self.objective.distill(logits[:n_roll], targets, lengths=batch.lengths[:n_answers], references=is_ref)
                loss_sum = result.loss_sum
                if mb.refs:
                    anchor, ce_sum, anchor_count, ce_tokens = self.objective.anchor(logits[n_roll:], batch.targets[n_roll:])
                    loss_sum = loss_sum + anchor
                    totals.sft_sum += ce_sum
                    totals.sft_tokens += ce_tokens
                    totals.anchor_count += anchor_count
                if self.guard is not None:
                    totals.nll_sum += float(sampled_nll(logits[:n_roll], batch.targets[:n_roll]).sum())
            # 5. backward of the sum; world_size undoes DDP/FSDP's average over ranks
            (loss_sum * world).backward()
        totals.loss_sum += float(loss_sum.detach())
        totals.n_selected += result.n_selected
        totals.weighted_count += result.weighted_count
        totals.n_tokens += result.n_tokens
        totals.entropy_sum += (result.mean_teacher_entropy or 0.0) * result.n_tokens
        totals.n_answers += n_answers

    def _watch(self, g: StepTotals) -> tuple[list[str], bool]:
        if self.guard is None or not g.n_sampled:
            return [], False
        health = RolloutStats.from_sums(g.n_sampled, repetition=g.rep_sum, truncated=g.cut_sum,
                                        nll=g.nll_sum / g.n_tokens if g.n_tokens else None,
                                        parsed=g.parse_sum if self.cfg.answer_format != "none" else None)
        reasons, collapsed = self.guard.check(health)
        fresh = self.guard.to_report(reasons, self.step + 1)
        if fresh:
            self.log.write(f"warning: step {self.step + 1}: the rollouts look degenerate ({'; '.join(fresh)}); "
                           f"a collapse may be starting (not repeated for {self.guard.quiet_steps} steps; every step's "
                           "verdict is in metrics.jsonl, `collapse`)")
        return reasons, collapsed

    # ---- the pieces of a step ----------------------------------------------------------------

    def _rollout(self, epoch: int, indices: list[int], totals: StepTotals, upcoming: list[int] = ()) -> MicroBatch:
        t0 = time.perf_counter()
        prompts = self.prompts.take(indices, then=upcoming)  # `upcoming` renders while this batch generates
        own = [p for p in prompts if self._samples_own(epoch, p.index, indices[0])] if self.cfg.on_policy else []
        if own:
            seeds = [rollout_seed(self.cfg.seed, epoch, p.index) for p in own]
            if self.engine.name != "hf":  # its own copy of the weights: nothing to gather under FSDP
                rollouts = self.engine.generate(self.hf, own, self.sampling, seeds)
                sampled, engine_logprobs = rollouts.answers, dict(zip((p.index for p in own), rollouts.logprobs))
            else:
                with unsharded(self.hf) if self.fsdp else contextlib.nullcontext():
                    if self.cfg.method == "skd":
                        vet = functools.partial(self.scorer.vet, self.records, own, k=self.cfg.skd_top_k)
                        sampled, skd = speculative_generate(self.hf, own, self.sampling, seeds, vet,
                                                            k=self.cfg.skd_top_k, draft=self.cfg.skd_draft)
                        totals.skd_replaced += skd.replaced
                        totals.skd_drafted += skd.drafted
                        totals.skd_calls += skd.teacher_calls
                    else:
                        sampled = generate(self.hf, own, self.sampling, seeds)
            if self.suppress:
                teacher.check_shared(sampled, self.suppress)
            flat = [a for prompt_answers in sampled for a in prompt_answers]
            totals.n_sampled += len(flat)
            texts = parser = None
            if self.cfg.answer_format == "navigation":
                from task.answer import parse_answer

                texts = self.tokenizer.batch_decode(flat, skip_special_tokens=True)
                parser = lambda text: parse_answer(text).action is not None  # noqa: E731
            rep, cut, parsed = rollout_sums(flat, self.sampling.max_new_tokens, self.eos_ids, texts=texts, parser=parser)
            totals.rep_sum += rep
            totals.cut_sum += cut
            totals.parse_sum += parsed or 0
        by_index = dict(zip((p.index for p in own), sampled)) if own else {}
        # the rest (all of them off-policy) train on their reference answer, one each
        answers = [by_index.get(p.index) or [reference_answer(self.records[p.index], self.tokenizer, self.eos_ids[0])]
                   for p in prompts]
        mb = MicroBatch(prompts, answers, sampled=[p.index in by_index for p in prompts])
        if own and self.engine.name != "hf":
            mb.engine_logprobs = [engine_logprobs.get(p.index) for p in prompts]
        if self.objective.sft_weight > 0:
            for p in prompts:
                if self.records[p.index].reference and not self.records[p.index].teacher_label:
                    mb.ref_prompts.append(p)
                    mb.refs.append([reference_answer(self.records[p.index], self.tokenizer, self.eos_ids[0])])
        totals.rollout_ms += (time.perf_counter() - t0) * 1e3
        return mb

    def _samples_own(self, epoch: int, index: int, first: int) -> bool:
        """Whether record `index` (of the micro-batch whose first record is `first`) gets the
        student's own samples this epoch (else its reference): always when it has none, else with
        probability on_policy_fraction, drawn per record or per micro-batch (`on_policy_draw`; a
        record is in one micro-batch an epoch, so `first` names it) from the seed, so that a
        resumed run draws alike."""
        fraction = self.cfg.on_policy_fraction
        if self.records[index].reference is None or fraction >= 1:
            return True
        key = first if self.cfg.on_policy_draw == "batch" else index
        return np.random.default_rng(mix_seed(self.cfg.seed, epoch, key, 0x6B64)).random() < fraction

    def autocast(self):
        """The context of every student forward: bf16 autocast on GPU (`autocast_bf16`), else none."""
        enabled = self.device.type == "cuda" and self.cfg.autocast_bf16
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=enabled)

    # ---- checkpoints and errors --------------------------------------------------------------

    def _save(self) -> Path:
        # What a resume reads back (`_resume`); the method, LoRA and step count are in config.yaml.
        self.ahead.discard(self.batches)  # rollouts made for the next step: a resumed run makes its own
        state = {"data": self.batches.state_dict(), "objective": self.objective.state_dict(),
                 "guard": self.guard.state_dict() if self.guard is not None else None}
        return checkpoint.save_checkpoint(
            self.out, self.step, model=self.hf, optimizer=self.optimizer, scheduler=self.scheduler,
            trainer_state=state, config=self.cfg, processor=self.processor, fsdp=self.fsdp,
            keep_last=self.cfg.keep_last, command=self.command,
        )

    def _error(self, text: str) -> None:
        dist_utils.print0(text, file=sys.stderr)

    # =========================================================================================
    # cleanup
    # =========================================================================================

    def cleanup(self) -> None:
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self.ahead.close()
        self.engine.close()
        if self.prompts is not None:
            self.prompts.close()
        if self.scorer is not None:
            self.scorer.close()
        self.log.close()
        if isinstance(self.log, MetricsLogger):  # not when setup refused the folder: it is not ours
            plot_curves(self.out / "metrics.jsonl", self.out / "curves.png")
        dist_utils.cleanup()
        if self.threads_before is not None:
            torch.set_num_threads(self.threads_before)


# ---------------------------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------------------------


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The run's config: on --resume the checkpoint's own config is the base, under a named preset,
    --config and the flags (`config.from_args`). `--resume auto` without a checkpoint in --out
    stays `auto` (the recipe then starts the run)."""
    base = None
    given = from_args(args)  # --resume and --out from the flags or --config, before the checkpoint's config
    ckpt = run_folder.resume_point(given.resume, given.out)
    if ckpt is not None:
        base = TrainConfig.load(ckpt / "config.yaml")
        args.resume = str(ckpt)
    return from_args(args, base).validate()


def train(cfg: TrainConfig, command: list[str] | None = None, overwrite: bool = False) -> int:
    """Run one training job; returns the exit code (`EXIT_CODES`). overwrite: delete the run
    already in `cfg.out` first (else a folder holding a run refuses unless resuming it)."""
    recipe = Recipe(cfg.validate(), command, overwrite)
    try:
        recipe.setup()
        return recipe.train()
    finally:
        recipe.cleanup()


def run_cli(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
        return train(cfg, launch_command(), overwrite=getattr(args, "overwrite", False))
    except checkpoint.SaveError as e:
        dist_utils.print0(f"error: {e}; free the space, then resume with --resume auto", file=sys.stderr)
        return EXIT_SAVE
    except (ConfigError, DataError, AttachError, checkpoint.CheckpointError, run_folder.RunFolderError) as e:
        dist_utils.print0(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except TeacherUnavailable as e:  # no teacher answered at start-up within --teacher-deadline
        dist_utils.print0(f"error: {e}", file=sys.stderr)
        return EXIT_TEACHER
    except SopdError as e:  # the teacher refused us at start-up (a wrong token, a bad request), or failed (5xx, busy)
        dist_utils.print0(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE if e.is_refusal else EXIT_TEACHER


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    from student_worker import config as config_module

    config_module.add_arguments(parser)
    # not a config field: deleting a folder is this launch's decision, not the run's (a resumed
    # run would inherit it from the checkpoint's config)
    parser.add_argument("--overwrite", action="store_true",
                        help="--out holds a run: delete its metrics, checkpoints, latest and curves first, and start afresh")
    return parser


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register `train` on the `sopd student` subparsers; the handler is `args.func(args)`."""
    parser = subparsers.add_parser("train", help="distil the teacher into a student (SOPD and baselines)",
                                   description=__doc__.split("\n\n")[0], epilog=EXIT_CODES,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(func=run_cli)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m student_worker.train", description=__doc__, epilog=EXIT_CODES,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run_cli(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
