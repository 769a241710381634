#!/usr/bin/env bash
# The GPU runs still owed (see BENCHMARKS.md), in the order to take them; each block fits one
# device call of 10 minutes. Usage on the device machine:  bash bench/device/owed_gpu_runs.sh N
# (carry .whl; results land in $OUT).
set -u
source bench/device/gpu_prelude.sh

# train NAME MINUTES KEEP -- RUN.PY FLAGS: one run of run.py for MINUTES (compile included), no
# saves but the last, its run dir brought back as $OUT/NAME.tgz; KEEP "ckpt": the final
# checkpoint (no buffer, but the envs' states: up to ~50 MB before compression) as
# $OUT/NAME_ckpt.tgz, an archive of its own (one over the 16 MiB a file may bring back loses the
# policy, not the curves; unpack both here: python run.py --restore DIR --eval-only); "-": dropped.
train() {
  local name=$1 minutes=$2 keep=$3
  shift 4
  timeout "$(python3 -c "print(int(60 * $minutes + 25))")" python run.py --max-minutes "$minutes" \
    --total-steps 400000000 --checkpoint-every 0 --no-checkpoint-buffer --run-dir "$OUT/$name" "$@" \
    2>&1 | if [ -n "${LOG_TO:-}" ]; then tee "$LOG_TO"; else cat; fi | grep -v -iE "warn|warp" | tail -4
  if [ "$keep" = ckpt ]; then
    (cd "$OUT" && tar czf "${name}_ckpt.tgz" "$name/checkpoints")
  fi
  rm -rf "$OUT/$name/checkpoints"
  (cd "$OUT" && tar czf "$name.tgz" "$name" && rm -rf "$name")
}
case "${1:-1}" in
  14) # issue 24: the flow's update at batch 8192 on ant, the per-sample reference against the
      # batched path (ms per piece, TF32 as a variant), then its kernels; then the whole loop with
      # the regime levers against Brax SAC
      timeout 280 python -m bench.flow_cost --time --tf32 --batch 8192 --traces hutchinson2 hutchinson --out "$OUT"/flow_cost.json \
        2>&1 | grep -v -iE "warn|warp" | tail -30
      timeout 120 python -m bench.flow_cost --kernels --no-account --batch 8192 --traces hutchinson2 \
        --out "$OUT"/flow_kernels.json 2>&1 | grep -v -iE "warn|warp" | tail -12
      timeout 190 python -m bench.throughput --env ant --num-envs 2048 --chunks 2 --variants fpdrl \
        fpdrl_delay2 fpdrl_actor_quarter fpdrl_ant_preset sac brax_sac --out "$OUT"/throughput_regime.json 2>&1 \
        | grep -v -iE "warn|warp" | tail -10 ;;
  15) # issue 23: --sweep's cost, a chunk's wall-clock with 1, 4 and 8 variants in one program,
      # the SAC mode and FP-DRL (ENVS: 512 in one call, 2048 in another)
      timeout 590 python -m bench.throughput --env ant --num-envs "${ENVS:-512}" --chunks 2 \
        --variants sac sac_x4 sac_x8 fpdrl fpdrl_x4 fpdrl_x8 --out "$OUT"/sweep_"${ENVS:-512}".json \
        2>&1 | grep -v -iE "warn|warp" | tail -10 ;;
  17) # issues 25 and 24 in one call: our SAC mode and FP-DRL on ant, MINUTES (2.5) each,
      # compile included, one after another (VARIANTS: any of those below), then the flow
      # update's ms per piece (reference vs batched, hutchinson2) and kernels (FLOW_COST=0: not).
      # The preset: the actor on 512 rows (a sixteenth of the batch), K = 2, the exact density in
      # the actor's losses; *_full: the actor on the whole batch; fpdrl_delay2: the actor every
      # second update; fpdrl_actor1024 / fpdrl_actor2048: on an eighth / a quarter of the batch;
      # fpdrl_logdet: the exact density in the critic's target too; fpdrl_trace_actor:
      # hutchinson2 in the actor's losses (the preset before the exact density); fpdrl_k4: K = 4;
      # fpdrl_upd2: 2 updates per vectorised step; fpdrl_enc2: a 2 x 256 state encoder;
      # fpdrl_autotune0: the preset without XLA's GPU autotuning (the compile is 49 s of a
      # 5-minute budget: does it shorten, and what does it cost in updates/s? Its config is
      # fpdrl's, so report it on its own: report would pool the two as seeds). Each
      # run dir comes back as $OUT/diag_<variant>.tgz (a call returns at most 8 files); unpack
      # them here and read with python -m fpdrl_mjx.report diag_* --at-minutes 2
      MINUTES=${MINUTES:-2.5}
      for v in ${VARIANTS:-sac fpdrl}; do
        xla=""
        case $v in
          sac) flags="--actor gaussian --critic mean --eval-every 8388608" ;;
          sac_full) flags="--actor gaussian --critic mean --eval-every 8388608 --actor-batch-size 8192" ;;
          fpdrl) flags="--eval-every 1048576" ;;
          fpdrl_full) flags="--eval-every 1048576 --actor-batch-size 8192" ;;
          fpdrl_delay2) flags="--eval-every 1048576 --policy-delay 2" ;;
          fpdrl_actor1024) flags="--eval-every 1048576 --actor-batch-size 1024" ;;
          fpdrl_actor2048) flags="--eval-every 1048576 --actor-batch-size 2048" ;;
          fpdrl_logdet) flags="--eval-every 1048576 --trace logdet" ;;
          fpdrl_trace_actor) flags="--eval-every 1048576 --actor-log-prob trace" ;;
          fpdrl_k4) flags="--eval-every 1048576 --flow-steps 4" ;;
          fpdrl_upd2) flags="--eval-every 1048576 --updates-per-step 2" ;;
          fpdrl_enc2) flags="--eval-every 1048576 --flow-encoder-layers 2" ;;
          fpdrl_autotune0) flags="--eval-every 1048576"; xla="--xla_gpu_autotune_level=0" ;;
          *) echo "block 17: unknown variant $v (sac sac_full fpdrl fpdrl_full fpdrl_delay2 fpdrl_actor1024 fpdrl_actor2048 fpdrl_logdet fpdrl_trace_actor fpdrl_k4 fpdrl_upd2 fpdrl_enc2 fpdrl_autotune0)" >&2
             continue ;;
        esac
        XLA_FLAGS=$(echo ${XLA_FLAGS:-} $xla) train diag_$v "$MINUTES" - -- --env ant --num-envs 2048 $flags
      done
      [ "${FLOW_COST:-1}" = 0 ] || timeout 150 python -m bench.flow_cost --time --kernels --no-account --batch 8192 \
        --traces hutchinson2 --out "$OUT"/flow_cost.json 2>&1 | grep -v -iE "warn|warp" | tail -12 ;;
  23) # issue 25's goal: the default command on ENV (ant; humanoid next), one seed (SEED) a call
      # with the card to itself, MINUTES (9: the longest a call allows) with the compile
      # included; three calls (SEED=0, 1, 2), then Brax PPO on the same card for as long (block
      # 4: TRAINERS=brax_ppo MINUTES=9 PPO_STEPS=280000000). FLAGS: more flags, TAG: a name for
      # them (humanoid takes ant's flow and critic settings, not measured against its own;
      # against its preset before them: TAG=before FLAGS="--actor-batch-size 8192
      # --flow-steps 4 --trace auto --actor-log-prob trace --num-layers 2
      # --no-critic-layer-norm"; a user's first run, no compile cache, its evals stepped
      # beside training as the preset has them: TAG=cold_default FLAGS="--compile-cache off"
      # MINUTES=5.5; with its evals in their own program, as the runs tagged cold had them:
      # TAG=cold_program FLAGS="--compile-cache off --no-eval-beside"). An eval every 1M env
      # steps (1.6 s each at 128 episodes on an H100 or H200 in its own program); the run dir
      # comes back as
      # $OUT/goal_<env>_seed<S>[_<TAG>].tgz and its console log (the compile times, the eval
      # program's among them) as the same name's .log: unpack the calls' archives here and join
      # them with python -m fpdrl_mjx.report goal_* --at-minutes 5 9
      name=goal_${ENV:-ant}_seed${SEED:-0}${TAG:+_$TAG}
      LOG_TO="${LOG_TO:-$OUT/$name.log}" train "$name" "${MINUTES:-9}" ckpt -- --env "${ENV:-ant}" \
        --seed "${SEED:-0}" --eval-every 1048576 ${FLAGS:-} ;;
  24) # issue 25: what held the flow back per update on ant after ~8M env steps before the
      # critics' LayerNorm (its train return plateaued near 2,100): the ant preset with one of
      # FP-DRL's two networks swapped, each with the card to itself: the Gaussian actor with the
      # quantile critic (GQ_MINUTES, 3: it runs fast), then the flow actor with the mean critic
      # (FM_MINUTES, 5.5); the run dirs come back as $OUT/diag_<variant>.tgz; unpack them here and
      # set them beside the preset's run (lever_layers1_critic_ln in
      # bench/results/2026-12-23_h100_ant_levers.json) with
      # python -m bench.at_steps diag_* --every 2097152 --keys train_return train_length alpha
      # (VARIANTS: one of the two)
      for v in ${VARIANTS:-gaussian_quantile flow_mean}; do
        case $v in
          # the actor on all 8192 rows, as in the SAC mode's reference run (H100, 2026-12-21)
          gaussian_quantile) flags="--actor gaussian --critic quantile --actor-batch-size 8192"
            m=${GQ_MINUTES:-3} ;;
          flow_mean) flags="--actor flow --critic mean"; m=${FM_MINUTES:-5.5} ;;
        esac
        train diag_$v "$m" ckpt -- --env ant --num-envs 2048 --eval-every 2097152 $flags
      done ;;
  25) # issue 25: levers on the ant preset (one Transformer block, LayerNorm critics), as single
      # runs, MINUTES (4: ~19M env steps) each with the card to itself, two a call (VARIANTS:
      # any of those below; SEED: another seed, its run named lever_<variant>_s<SEED>; FLAGS: added
      # to each, e.g. --compile-cache off); the run dirs come back as $OUT/lever_<variant>.tgz:
      # unpack them here and set them beside the preset's runs at equal env steps with
      # python -m bench.at_steps (hosts' compile times differ by 15-20 s: not by wall-clock)
      for v in ${VARIANTS:-critic512 actor_lr1e-3}; do
        case $v in
          # FastSAC's regime: gamma 0.97, tau 0.125, 768-wide critics
          gamma0.97) flags="--gamma 0.97" ;;
          gamma0.97_tau0.1) flags="--gamma 0.97 --tau 0.1" ;;  # together the preset's equal per env step
          tau0.1) flags="--tau 0.1" ;;
          critic512) flags="--critic-hidden 512 512 512" ;;  # at the preset's critic rate, 1e-3
          critic_lr3e-4) flags="--critic-lr 3e-4" ;;  # the preset's critic rate undone
          actor_lr1e-3) flags="--actor-lr 1e-3" ;;  # the known-critic probe fits faster, but folds
          target_logdet) flags="--trace logdet" ;;  # the exact density in the target too
          quantiles16) flags="--num-quantiles 16" ;;
          # the entropy target, both ways (at two blocks and plain critics neither moved the
          # plateau per env step)
          target_entropy-12) flags="--target-entropy -12" ;;
          target_entropy-4) flags="--target-entropy -4" ;;
          # the preset's choices undone: two blocks, plain critics
          layers2) flags="--num-layers 2" ;;
          critic_plain) flags="--no-critic-layer-norm" ;;
          # cost levers (compare by wall-clock too: python -m fpdrl_mjx.report lever_* --at-minutes 4)
          batch4096) flags="--batch-size 4096" ;;  # half the target's rows: 30% less per env step
          batch16384) flags="--batch-size 16384 --actor-batch-size 1024" ;;  # twice the rows (the actor's share kept)
          *) echo "block 25: unknown variant $v"; continue ;;
        esac
        train "lever_$v${SEED:+_s$SEED}" "${MINUTES:-4}" - -- --env ant --num-envs 2048 --eval-every 2097152 \
          $flags ${SEED:+--seed "$SEED"} ${FLAGS:-}
      done ;;
  26) # issue 25: the default ant command's cold start: first a run of MINUTES (2) into an
      # empty cache, as a user's first run (train_chunk compiling beside init; its first chunk
      # at 67.9 s and 396 updates/s on an H100, BENCHMARKS' H100 section on the cold start);
      # then by XLA setting (AUTOTUNE: GPU autotune levels, 0 by default; "4 0" adds XLA's
      # default): each compiles cold into a cache folder of its own with --compile-only (the
      # seconds per program), then trains MINUTES from that cache with the card to itself:
      # what a lower level costs in updates/s (level 0: 203 against 396). The run dirs come
      # back as $OUT/cold_*.tgz; python -m fpdrl_mjx.report cold_* --at-minutes 2 and their
      # records' updates_per_s (the run's compile_s: ~0 where the cache held its programs)
      train cold_start "${MINUTES:-2}" - -- --env ant --num-envs 2048 --eval-every 2097152 \
        --compile-cache "$(mktemp -d /tmp/xla_cache_XXXX)"
      for level in ${AUTOTUNE:-0}; do
        dir=$(mktemp -d /tmp/xla_cache_XXXX)
        echo "autotune level $level:"
        XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=$level" timeout 240 python run.py \
          --env ant --num-envs 2048 --total-steps 400000000 --eval-every 2097152 --compile-only \
          --compile-cache "$dir" 2>&1 \
          | grep -v -iE "warn|warp" | tail -2
        XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=$level" train cold_autotune$level \
          "${MINUTES:-2}" - -- --env ant --num-envs 2048 --eval-every 2097152 --compile-cache "$dir"
      done ;;
  27) # issue 25: the cold start's compile by XLA:GPU setting (59-114 s of the goal's 5 minutes).
      # Each of VARIANTS runs the default ant command cold (--compile-cache off) for CHUNKS (5)
      # chunks, not a wall-clock (a compile of ~115 s would outlast a short one), without evals,
      # XLA_FLAGS set to: default (XLA's own), notriton (cuBLAS for every GEMM: no
      # Triton tilings to autotune), notriton0 (that, and no autotuning: cuBLAS's heuristic
      # picks), tune1 (autotuning without its buffer initialisation and result checks; XLA's
      # default level is 4). Measured on an H100 (BENCHMARKS.md, 2026-12-24): each faster
      # compile costs more in updates/s than it saves, so XLA's defaults stay. A variant
      # starts only while the call is at most LAST_START (430) s in (170 s of 600 left; lower it
      # for a call with less device time); the next call: those not reached, named in VARIANTS.
      # One line each: compile_s, the first record's
      # wall-clock, median updates/s and env-steps/s; the run dirs come back as $OUT/xla_*.tgz
      for v in ${VARIANTS:-default notriton tune1 notriton0}; do
        if [ "$SECONDS" -gt "${LAST_START:-430}" ]; then echo "== $v: not reached (${SECONDS} s into the call)"; continue; fi
        case $v in
          default) f="" ;;
          notriton) f="--xla_gpu_enable_triton_gemm=false" ;;
          notriton0) f="--xla_gpu_enable_triton_gemm=false --xla_gpu_autotune_level=0" ;;
          tune1) f="--xla_gpu_autotune_level=1" ;;
          *) echo "unknown variant $v"; continue ;;
        esac
        xf="${XLA_FLAGS:-} $f"
        xf="$(echo $xf)"  # no stray spaces: XLA reads a value not starting with -- as a file name
        echo "== $v: XLA_FLAGS=$xf"
        (
          if [ -n "$xf" ]; then export XLA_FLAGS="$xf"; else unset XLA_FLAGS; fi
          if [ "$v" = default ]; then  # XLA:GPU's own timers of its compile's phases
            export TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=gpu_compiler=1,nvptx_compiler=1
            export LOG_TO="$OUT/xla_log.txt"
          fi
          train "xla_$v" 2.8 - -- --env ant --eval-episodes 0 --compile-cache off \
            --total-steps $((262144 * ${CHUNKS:-5}))
        )
        if [ -f "$OUT/xla_log.txt" ]; then  # keep the timers' lines only
          grep -E " time: " "$OUT/xla_log.txt" | sed -E 's/^[^]]*\] //' | cut -c1-240 > "$OUT/xla_timers.txt"
          rm "$OUT/xla_log.txt"
          echo "XLA timers: $(wc -l < "$OUT/xla_timers.txt") lines"
          python3 bench/device/longest_timers.py "$OUT/xla_timers.txt"
        fi
        python3 - "$OUT/xla_$v.tgz" <<'PY'
import json, statistics, sys, tarfile
with tarfile.open(sys.argv[1]) as t:
    m = [x for x in t.getmembers() if x.name.endswith("metrics.jsonl")]
    lines = t.extractfile(m[0]).read().decode().splitlines() if m else []
recs = [json.loads(line) for line in lines if line]
if not recs:
    sys.exit("no record: the run ended before its first chunk")
ups = [r["updates_per_s"] for r in recs[1:]] or [float("nan")]
sps = [r["env_steps_per_s"] for r in recs[1:]] or [float("nan")]
print(f"compile_s {recs[0]['compile_s']:.1f}, first record {recs[0]['wall_time_s']:.1f} s, "
      f"{len(recs)} records, median {statistics.median(ups):.0f} upd/s, "
      f"{statistics.median(sps):.0f} env-steps/s")
PY
      done ;;
  18) # issue 27: FP-DRL on gymnasium's Ant-v4 (111 obs, contact forces; MJX's JAX physics) and
      # Playground's dmc/CheetahRun (ENVS_V4: any tasks), MINUTES each, their presets (the
      # locomotion scale); the run dirs are $OUT/task_<name, / as ->
      for e in ${ENVS_V4:-Ant-v4 dmc/CheetahRun}; do
        d="$OUT"/task_${e//\//-}
        timeout $((60 * ${MINUTES:-4} + 30)) python run.py --env "$e" --max-minutes "${MINUTES:-4}" \
          --total-steps 400000000 --eval-every 1048576 --checkpoint-every 0 --no-checkpoint-buffer \
          --run-dir "$d" 2>&1 | grep -v -iE "warn|warp" | tail -4
        rm -rf "$d"/checkpoints
      done ;;
  19) # issue 25, after block 17: the regime every learner here shares, on ant with the SAC
      # mode (the cheap learner: ~300k env-steps/s): gamma x tau as 4 members of one program
      # (--sweep), then the same with the critics' LayerNorm and a small initial alpha
      # (FastTD3 / FastSAC's regime), MINUTES each (compile included); join with
      # python -m fpdrl_mjx.report $OUT/regime_*
      for ln in plain ln; do
        extra=$([ "$ln" = ln ] && echo "--critic-layer-norm --init-alpha 0.01")
        timeout $((60 * ${MINUTES:-4} + 40)) python run.py --env ant --num-envs 2048 \
          --actor gaussian --critic mean --sweep gamma=0.97,0.99 --sweep tau=0.005,0.1 \
          --max-minutes "${MINUTES:-4}" --total-steps 400000000 --eval-every 8388608 \
          --checkpoint-every 0 --no-checkpoint-buffer --run-dir "$OUT"/regime_sac_$ln $extra \
          2>&1 | grep -v -iE "warn|warp" | tail -4
        rm -rf "$OUT"/regime_sac_$ln/checkpoints
      done ;;
  20) # issue 25: FP-DRL on ant in the regime block 19 picks (REGIME: its flags, by default
      # FastSAC's: gamma 0.97, tau 0.1, critic LayerNorm, alpha from 0.01), MINUTES
      timeout $((60 * ${MINUTES:-5} + 40)) python run.py --env ant --num-envs 2048 \
        ${REGIME:---gamma 0.97 --tau 0.1 --critic-layer-norm --init-alpha 0.01} \
        --max-minutes "${MINUTES:-5}" --total-steps 400000000 --eval-every 1048576 \
        --checkpoint-every 0 --no-checkpoint-buffer --run-dir "$OUT"/regime_fpdrl 2>&1 \
        | grep -v -iE "warn|warp" | tail -4
      rm -rf "$OUT"/regime_fpdrl/checkpoints ;;
  21) # issue 25: one number of the flow's regime on ant, FP-DRL at the ant preset as members of
      # one program (SWEEP, by default the actor's learning rate; SWEEP=init_alpha=1.0,0.1 next:
      # from 1, alpha is still above 0.4 after a third of a 5-minute run); each member gets 1/n
      # of the updates a single run would: compare per update, and beside block 17's single
      # run; MINUTES; SEEDS: each setting on that many seeds (--num-seeds), e.g.
      # SWEEP=tau=0.005,0.02 SEEDS=3
      sweep=${SWEEP:-actor_lr=3e-4,1e-3,3e-3}
      d="$OUT"/sweep_${sweep%%=*}
      timeout $((60 * ${MINUTES:-5} + 40)) python run.py --env ant --num-envs 2048 \
        --sweep "$sweep" ${SEEDS:+--num-seeds "$SEEDS"} --max-minutes "${MINUTES:-5}" --total-steps 400000000 \
        --eval-every 1048576 --checkpoint-every 0 --no-checkpoint-buffer \
        --run-dir "$d" 2>&1 | grep -v -iE "warn|warp" | tail -4
      rm -rf "$d"/checkpoints ;;
  16) # issue 26: the paper's comparison, ALGOS (two a call: 4 minutes each, compile included)
      # on ENV (halfcheetah, then ant), 3 seeds vmapped in one program each, the algo's defaults
      # over the env's preset; join every call's run dirs with python -m fpdrl_mjx.report
      for a in ${ALGOS:-fpdrl sac}; do
        timeout $((60 * ${MINUTES:-4} + 30)) python run.py --env "${ENV:-halfcheetah}" --algo "$a" \
          --num-seeds 3 --max-minutes "${MINUTES:-4}" --total-steps 400000000 --eval-every 1048576 \
          --checkpoint-every 0 --no-checkpoint-buffer --run-dir "$OUT"/cmp_"${ENV:-halfcheetah}"_$a \
          2>&1 | grep -v -iE "warn|warp" | tail -4
        rm -rf "$OUT"/cmp_"${ENV:-halfcheetah}"_$a/checkpoints
      done ;;
  1)  # issue 2: ~5 min of FP-DRL on ant at 2048 envs, then its metrics and plot (an eval per
      # ~1M steps: one costs ~3 s of physics on an H100, BENCHMARKS.md 2026-12-15)
      # (the run dir is under $OUT, so a run cut short by the call's limit still returns its metrics)
      timeout $((60 * ${MINUTES:-5} + 200)) python run.py --env ant --num-envs 2048 --max-minutes "${MINUTES:-5}" \
        --eval-every 1048576 --checkpoint-every 0 --no-checkpoint-buffer --run-dir "$OUT"/ant 2>&1 \
        | grep -v -iE "warn|warp" | tail -40
      rm -rf "$OUT"/ant/checkpoints
      # issue 10: where one env step's time goes (stages and kernels), ant at both sizes
      timeout 150 python -m bench.profile_step --envs ant --sizes ${PROFILE_SIZES:-2048 8192} --reps 5 \
        --trace-steps 3 --out "$OUT"/profile.json 2>&1 | grep -v -iE "warn|warp" | tail -8 ;;
  2)  # issues 4 and 10: raw MJX stepping, variant by variant
      timeout 560 python -m bench.env_step --envs ant --sizes 8192 --steps 50 \
        --variants brax ours ours-triton-gemm ours-cg brax-nocmdbuf mjx-direct --out "$OUT"/env_step.json 2>&1 \
        | grep -v -iE "warn|warp" | tail -20 ;;
  3)  # issue 4: whole-loop throughput, ours vs Brax SAC at equal batch / UTD / widths
      timeout 560 python -m bench.throughput --env ant --num-envs 2048 --out "$OUT"/throughput.json 2>&1 \
        | grep -v -iE "warn|warp" | tail -14 ;;
  4)  # issue 4: eval return against wall-clock, ours vs Brax PPO vs Brax SAC: two trainers of
      # 4 minutes a call (compile included), e.g. TRAINERS="ours brax_ppo", then TRAINERS=brax_sac;
      # put together after with python -m bench.learning --merge A/learning.json B/learning.json --trainers;
      # OURS_FLAGS tries other settings for ours (e.g. "--batch-size 2048": the loop is bound by
      # the flow's updates/s, 91 at batch 8192 on an H100, so smaller batches buy more updates)
      # PPO_STEPS: Brax PPO's env steps (its default 100M end at ~5 minutes on an H200);
      # EVALS: Brax's evaluations over its steps (SAC's first one came at 1.9 minutes); ENV: the
      # task (ant; humanoid: Brax PPO takes its colab's humanoid settings)
      timeout 590 python -m bench.learning --env "${ENV:-ant}" --minutes "${MINUTES:-4}" \
        --ours-flags "--eval-every 1048576 ${OURS_FLAGS:-}" \
        --ppo-steps "${PPO_STEPS:-100000000}" --evals "${EVALS:-40}" \
        --trainers ${TRAINERS:-ours brax_ppo} --out-dir "$OUT"/learn 2>&1 \
        | grep -v -iE "warn|warp" | tail -12 ;;
  5)  # issues 7 and 6: 3 seeds vmapped vs 3 sequential runs; cost of --deterministic
      timeout 590 python -m bench.seeds --env ant --num-envs 2048 --total-steps 524288 \
        --out "$OUT"/seeds.json 2>&1 | grep -v -iE "warn|warp" | tail -12 ;;
  6)  # issue 9: the ablations on halfcheetah (several calls' worth: pass a subset of variants);
      # one trains at a time while the next one compiles (run.py --compile-only); the run dirs
      # come back as one archive (a call returns at most 8 files), made even when cut short;
      # put calls together here with `python -m fpdrl_mjx.report` / `.plot` on all run dirs
      # (a snapshot every 30 s too, so a call cut short by the device's own limit returns the
      # variants done; ABL_TIMEOUT bounds the whole block, VTIMEOUT each variant)
      snap() { tar -czf /tmp/abl.part.tgz -C /tmp --exclude checkpoints --exclude tb abl 2>/dev/null \
        && mv /tmp/abl.part.tgz "$OUT"/abl.tgz; }
      # a variant cut short in an earlier call on this warm machine is run again from scratch
      for v in ${VARIANTS:-fpdrl sac}; do rm -rf "/tmp/abl/$v"; done
      (while sleep 30; do snap; done) & snapper=$!
      timeout "${ABL_TIMEOUT:-570}" python -m bench.ablations --env halfcheetah --total-steps "${STEPS:-1048576}" \
        --eval-every "${EVAL:-262144}" --timeout-s "${VTIMEOUT:-560}" \
        --num-envs "${NUM_ENVS:-2048}" --extra "${EXTRA:-}" \
        --variants ${VARIANTS:-fpdrl sac} --out-dir /tmp/abl 2>&1 | grep -v -iE "warn|warp" | tail -20
      kill "$snapper"; wait "$snapper" 2>/dev/null; snap ;;
  7)  # issue 10: MJX's Warp implementation (carry .wp1 with .whl, then .wp2, in two warm calls,
      # see bench/device/fetch_warp.sh): raw stepping, ours on JAX vs ours on Warp in the same call,
      # then a short FP-DRL training run on Warp
      source bench/device/warp_unpack.sh || exit 1
      timeout 240 python -m bench.env_step --envs ant --sizes 2048 8192 --variants ours warp \
        --steps 20 --out "$OUT"/env_step_warp.json 2>&1 | grep -v -iE "warn" | tail -6
      timeout 90 python -m bench.env_step --envs humanoid --sizes 8192 --variants warp \
        --steps 20 --out "$OUT"/env_step_warp_humanoid.json 2>&1 | grep -v -iE "warn" | tail -3
      [ "${MINUTES:-2}" = 0 ] && exit 0  # MINUTES=0: the stepping comparison only
      timeout 200 python run.py --env ant --num-envs 2048 --physics warp --max-minutes "${MINUTES:-2}" \
        --eval-every 1048576 --checkpoint-every 0 --no-checkpoint-buffer --run-dir /tmp/antw 2>&1 \
        | grep -v -iE "warn" | tail -20
      cp /tmp/antw/metrics.jsonl "$OUT"/metrics_warp.jsonl ;;
  8)  # issue 4: cost of the log-prob (trace modes at d = 8 and 17) and of bf16 matmuls, then
      # the whole loop with bf16 matmuls
      timeout 330 python -m bench.logprob --batch-size 8192 --out "$OUT"/logprob.json 2>&1 \
        | grep -v -iE "warn" | tail -14
      timeout 250 python -m bench.throughput --env ant --num-envs 2048 --variants fpdrl fpdrl_bf16 sac sac_bf16 \
        --out "$OUT"/throughput_bf16.json 2>&1 | grep -v -iE "warn|warp" | tail -8 ;;
  9)  # issue 4: XLA's memory account of the compiled train_chunk at three sizes
      timeout 400 python -m bench.memory --sizes 256 2048 8192 --compile --out "$OUT"/memory.json \
        -- --env ant 2>&1 | grep -v -iE "warn|warp" | tail -6 ;;
  10) # the flow's log-prob on ant: the paper's trace (Hutchinson at d = 8) against its
      # second-order form (same cost) and the exact per-step log|det| (~3x the actor's cost), one
      # seed each: whole-loop speed, returns, and whether entropy_true stays near the target
      # (BENCHMARKS.md, the probe's findings 4-7); two values fit a call: TRACES=logdet another
      timeout 590 python -m bench.parity --env ant --num-envs 2048 --total-steps "${STEPS:-1572864}" \
        --seeds 1 --flag trace --values ${TRACES:-hutchinson hutchinson2} \
        --extra "--eval-every 524288" \
        --out "$OUT"/trace_ant.json 2>&1 | grep -v -iE "warn|warp" | tail -8 ;;
  11) # issue 4: where the whole loop's time goes, part by part (a profile of one chunk of
      # FP-DRL and of the SAC mode: rollout, replay, each loss), with XLA's command buffers off
      # so that each kernel names its instruction (with them on, 2026-12-16 on an H100, 98% of
      # the kernels named only their CUDA graph); block 3 again gives the ratios against Brax SAC
      timeout 500 python -m bench.profile_loop --env ant --num-envs 2048 --iters-per-chunk 8 \
        --variants fpdrl sac --out "$OUT"/profile_loop.json 2>&1 | grep -v -iE "warn|warp" | tail -28 ;;
  12) # issue 4: scaling, whole-loop env-steps/s at each envs count (2048 is block 3's); each
      # size compiles its own programs, so FP-DRL (~110 s a compile) takes two sizes a call:
      # VARIANTS="raw sac" first, then VARIANTS=fpdrl SIZES="256 1024", then SIZES="4096 8192"
      for n in ${SIZES:-256 1024 4096 8192}; do
        timeout 280 python -m bench.throughput --env ant --num-envs "$n" --variants ${VARIANTS:-raw sac} \
          --chunks 2 --out "$OUT"/scaling_"$n".json 2>&1 | grep -v -iE "warn|warp" | tail -6
      done ;;
  28) # issue 25: --eval-beside's cost in the loop on ant at 2048 envs, its 256 eval rows (the
      # goal runs' evals: 2 slots of 128) against the same evals in their own program (chunk
      # time, so updates/s: the in-program evals are paid between chunks), then the eval's cost
      # each way and the beside episodes against the program's (bench.eval_beside, which writes
      # each piece as it comes)
      timeout 300 python -m bench.throughput --env ant --num-envs 2048 --chunks 4 \
        --variants fpdrl_ant_preset_evals fpdrl_ant_preset_beside --out "$OUT"/throughput_beside.json \
        2>&1 | grep -v -iE "warn|warp" | tail -4
      timeout 280 python -m bench.eval_beside --out "$OUT"/eval_beside.json -- --env ant 2>&1 \
        | grep -v -iE "warn|warp" | tail -8 ;;
  29) # issue 25's goal as a user runs it: the default command itself on ENV (ant), one seed
      # (SEED) a call, no compile cache (a first run): its preset's 45M env steps (~9 minutes on
      # an H100), an eval every 1M beside training, checkpoints every 4.2M with the replay
      # buffer (the goal runs of block 23 had none: what they cost); --max-minutes (MINUTES, 9)
      # only guards the call's limit. The run dir (checkpoints dropped) comes back as
      # $OUT/default_<env>_seed<S>.tgz, its console as .log: python -m fpdrl_mjx.report
      # default_* --at-minutes 3 4 5 9, and the records' setup_s. A candidate for the preset:
      # FLAGS its flags, TAG its name (default_<env>_seed<S>_<TAG>), e.g. humanoid's critics at
      # ant's rate: ENV=humanoid TAG=critic_lr1e-3 FLAGS="--critic-lr 1e-3"
      name=default_${ENV:-ant}_seed${SEED:-0}${TAG:+_$TAG}
      timeout 575 python run.py --env "${ENV:-ant}" --num-envs 2048 --seed "${SEED:-0}" \
        --compile-cache off --max-minutes "${MINUTES:-9}" --run-dir "$OUT/$name" ${FLAGS:-} 2>&1 \
        | tee "$OUT/$name.log" | grep -v -iE "warn|warp" | tail -4
      rm -rf "$OUT/$name/checkpoints"
      (cd "$OUT" && tar czf "$name.tgz" "$name" && rm -rf "$name") ;;
esac
