#!/usr/bin/env bash
# The shipped checkpoints, from the corpora up: the commands that made checkpoints/base and
# checkpoints/adapter (docs/policy.md, checkpoints/README.md). Every step is seeded and resumes
# from its --out folder after an interruption, so running this again continues where it stopped.
# On 2 CPU cores the whole chain takes a few hours; set STAGE to run one step.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck disable=SC1091
source .venv/bin/activate

DATA=${DATA:-runs/data}
TRAIN=${TRAIN:-runs/train}
THREADS=${THREADS:-2}
STAGE=${STAGE:-all}
DS=cueflow_rt.sim.dataset

want() { [[ $STAGE == all || $STAGE == "$1" ]]; }
# Experiments that are not part of `all` (the shipped checkpoints do not depend on them).
only() { [[ $STAGE == "$1" ]]; }

if want data; then
    # Corrective (DART-style) demonstrations: the arm is pushed off the plan by a slowly varying
    # joint offset of 0.04 rad (std) on free moves while the labels stay the expert's targets.
    NOISE=(--action-noise 0.04 --workers "$THREADS")
    [[ -f $DATA/pretrain/meta/info.json ]] ||
        cueflow gen-data pretrain -o "$DATA/pretrain" --episodes 1000 "${NOISE[@]}"
    [[ -f $DATA/finetune/meta/info.json ]] || cueflow gen-data finetune -o "$DATA/finetune" "${NOISE[@]}"
    [[ -f $DATA/counterfactual/meta/info.json ]] ||
        cueflow gen-data counterfactual -o "$DATA/counterfactual" "${NOISE[@]}"
fi

if want pretrain; then
    # Pretraining: the broad corpus (many colours, never the fine-tuning bags or tags).
    cueflow train base --dataset $DS:load_demo_dataset --dataset-arg root="$DATA/pretrain" \
        --out "$TRAIN/base_pretrain" --steps 8000 --save-every 200 --threads "$THREADS" --seed 0
fi

if want finetune; then
    # Fine-tuning on the 80 demonstrations; a third of the samples get the generic prompt (the
    # target descriptor removed) so the base learns "pick a bag", which the cue disambiguates.
    cueflow train base --init "$TRAIN/base_pretrain" --dataset $DS:load_demo_dataset \
        --dataset-arg root="$DATA/finetune" --out "$TRAIN/base" --steps 3000 --lr 1e-4 \
        --warmup-steps 100 --generic-prompt-prob 0.3 --save-every 250 --threads "$THREADS" --seed 0
fi

if want adapter; then
    # The adapter on the frozen fine-tuned base: fine-tuning set + counterfactuals, the
    # deployment prompt for half the samples, the paper's swap and visual-token masking.
    cueflow train adapter --base "$TRAIN/base" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$DATA/finetune,$DATA/counterfactual" --out "$TRAIN/adapter" \
        --steps "${ADAPTER_STEPS:-5000}" --modulation "${MODULATION:-per_position}" \
        --generic-prompt-prob 0.5 --swap-prob 0.2 --visual-mask-prob 0.1 \
        --save-every 250 --threads "$THREADS" --seed 0
fi

if only dagger; then
    # Two DAgger rounds on the 80 fine-tuning scenes (docs/results/dagger.md): a base drives, the
    # re-planning labeller labels every visited state with its next chunk (30 % of the chunks
    # executed are the labeller's), and the base is fine-tuned on the demonstrations plus every
    # round's rollouts; round 2 is driven by round 1's base. Resumable like the other stages
    # (rollouts are kept under parts/). Not part of `all`: the shipped checkpoints do not use it.
    [[ -f $DATA/dagger/meta/info.json ]] ||
        python -m cueflow_rt.sim.dagger --base "$TRAIN/base" --scenes-from "$DATA/finetune" \
            -o "$DATA/dagger" --rollouts 1 --beta 0.3
    cueflow train base --init "$TRAIN/base" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$DATA/finetune,$DATA/dagger" --out "$TRAIN/base_dagger1" --steps 2000 \
        --lr 1e-4 --warmup-steps 100 --generic-prompt-prob 0.3 --save-every 200 \
        --threads "$THREADS" --seed 0
    [[ -f $DATA/dagger2/meta/info.json ]] ||
        python -m cueflow_rt.sim.dagger --base "$TRAIN/base_dagger1" --scenes-from "$DATA/finetune" \
            -o "$DATA/dagger2" --rollouts 1 --beta 0.3
    cueflow train base --init "$TRAIN/base_dagger1" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$DATA/finetune,$DATA/dagger,$DATA/dagger2" \
        --out "$TRAIN/base_dagger2" --steps 1200 --lr 1e-4 --warmup-steps 50 \
        --generic-prompt-prob 0.3 --save-every 200 --threads "$THREADS" --seed 0
fi

# The DAgger-2 base ($BASE_D2) fine-tuned 1,200 steps into $1 on the corpora $2 (comma-separated),
# with any further flags (augmentation): the recipe of every pretraining-scene base below.
tune_dagger2() {
    local out=$1 roots=$2
    shift 2
    cueflow train base --init "$BASE_D2" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$roots" --out "$out" --steps 1200 --lr 1e-4 --warmup-steps 50 \
        --generic-prompt-prob 0.3 --save-every 200 --threads "$THREADS" --seed 0 "$@"
}

# The shipped adapter's recipe (the `adapter` stage's defaults) on the frozen base $1, the
# corpora $2 (comma-separated), into $3, with any further flags: the adapters of the experiment
# stages below.
# Flags after the third argument are appended, so they override the recipe's (argparse keeps
# the last value of a repeated flag).
adapter_recipe() {
    cueflow train adapter --base "$1" --dataset $DS:load_demo_datasets --dataset-arg roots="$2" \
        --out "$3" --steps 5000 --modulation per_position --generic-prompt-prob 0.5 \
        --swap-prob 0.2 --visual-mask-prob 0.1 --save-every 250 --threads "$THREADS" --seed 0 \
        "${@:4}"
}

if only dagger_pretrain; then
    # DAgger on scenes of the pretraining generator (docs/results/steered_dagger.md): the
    # DAgger-2 base steered by its adapter drives 120 of them (bag colours and proportions the
    # fine-tuning scenes never show), the re-planning labeller labels every visited state, and
    # the DAgger-2 base is fine-tuned 1,200 steps on the fine-tuning set, the third round's
    # rollouts and these. BASE_AUG adds training augmentation (e.g. "--colour-jitter 0.6
    # --random-shift 4", or "--channel-swap 0.5"), BASE_OUT names the output folder. Needs
    # STAGE=dagger_adapter's corpora. Not part of `all`.
    BASE_D2=${BASE_D2:-$TRAIN/base_dagger2}
    ADAPTER_D2=${ADAPTER_D2:-$TRAIN/adapter_d2}
    [[ -f $DATA/dagger_pre/meta/info.json ]] ||
        python -m cueflow_rt.sim.dagger --base "$BASE_D2" --adapter "$ADAPTER_D2" \
            --corpus pretrain --scenes 120 -o "$DATA/dagger_pre" --beta 0.3
    # shellcheck disable=SC2086  # BASE_AUG is a list of flags
    tune_dagger2 "${BASE_OUT:-$TRAIN/base_dpre${BASE_AUG:+_aug}}" \
        "$DATA/finetune,$DATA/dagger_d2,$DATA/dagger_pre" ${BASE_AUG:-}
fi

if only dagger_tagged; then
    # Setting III's close (docs/results/steered_dagger.md, "Channel swaps, and tagged bags"):
    # the pretraining-scene base with channel swaps, a DAgger round on tagged pretraining
    # scenes driven by it and adapter d2, the fine-tuning with that round added, then a last
    # 300-step pass on the setting-I corpora alone, which gives back setting I. The last base
    # is checkpoints/experiments/tagged/base. Needs STAGE=dagger_adapter's corpora and
    # STAGE=dagger_pretrain's rollouts (runs/data/dagger_pre). Not part of `all`.
    BASE_D2=${BASE_D2:-$TRAIN/base_dagger2}
    ADAPTER_D2=${ADAPTER_D2:-$TRAIN/adapter_d2}
    tune_dagger2 "$TRAIN/base_dpre_swap" "$DATA/finetune,$DATA/dagger_d2,$DATA/dagger_pre" \
        --channel-swap 0.5
    [[ -f $DATA/dagger_pre_tagged/meta/info.json ]] ||
        python -m cueflow_rt.sim.dagger --base "$TRAIN/base_dpre_swap" --adapter "$ADAPTER_D2" \
            --corpus pretrain_tagged --scenes 120 -o "$DATA/dagger_pre_tagged" --beta 0.3
    tune_dagger2 "$TRAIN/base_dpre_tag" \
        "$DATA/finetune,$DATA/dagger_d2,$DATA/dagger_pre,$DATA/dagger_pre_tagged" --channel-swap 0.5
    cueflow train base --init "$TRAIN/base_dpre_tag" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$DATA/finetune,$DATA/dagger_d2" --out "$TRAIN/base_tagged" \
        --steps 300 --lr 5e-5 --warmup-steps 20 --generic-prompt-prob 0.3 --save-every 100 \
        --threads "$THREADS" --seed 0
fi

if only views; then
    # The mobile base's viewpoint (docs/results/steered_dagger.md, "Many viewpoints"): 400
    # expert demonstrations of fine-tuning scenes, each seen from a third-person camera placed
    # anew (corpora.VIEWS), an 800-step pass of the tagged base on them with the setting-I
    # corpora, and the adapter recipe on that base with them added: checkpoints/experiments/views.
    # Needs STAGE=dagger_tagged's base (or the committed checkpoints/experiments/tagged/base as
    # BASE_TAGGED) and STAGE=dagger_adapter's corpora. Not part of `all`.
    BASE_TAGGED=${BASE_TAGGED:-$TRAIN/base_tagged}
    [[ -f $DATA/finetune_views/meta/info.json ]] ||
        cueflow gen-data finetune_views -o "$DATA/finetune_views" --episodes 400 \
            --action-noise 0.04 --workers "$THREADS"
    cueflow train base --init "$BASE_TAGGED" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$DATA/finetune,$DATA/dagger_d2,$DATA/finetune_views" \
        --out "$TRAIN/base_views" --steps 800 --lr 5e-5 --warmup-steps 20 \
        --generic-prompt-prob 0.3 --save-every 100 --threads "$THREADS" --seed 0
    adapter_recipe "$TRAIN/base_views" \
        "$DATA/finetune,$DATA/counterfactual,$DATA/dagger_d2,$DATA/finetune_views" \
        "$TRAIN/adapter_views"
fi

if only hue; then
    # Setting III from the viewpoint pair (docs/results/hue.md): the views base 400 more steps
    # on the views stage's corpora plus 300 tagged pretraining-generator demonstrations, half of
    # the samples turned to a random hue (--hue-rotation 0.5), then the adapter recipe on that
    # base with the same corpora and augmentation: checkpoints/experiments/hue. Without the
    # hue rotation the same pass keeps setting III at 0 %. Needs STAGE=views's corpora and base
    # (or the committed checkpoints/experiments/views/base as VIEWS_BASE) and
    # STAGE=dagger_adapter's corpora. Not part of `all`.
    VIEWS_BASE=${VIEWS_BASE:-$TRAIN/base_views}
    [[ -f $DATA/pretrain_tagged/meta/info.json ]] ||
        cueflow gen-data pretrain_tagged -o "$DATA/pretrain_tagged" --episodes 300 \
            --action-noise 0.04 --workers "$THREADS"
    HUE_CORPORA=$DATA/finetune,$DATA/dagger_d2,$DATA/finetune_views,$DATA/pretrain_tagged
    cueflow train base --init "$VIEWS_BASE" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$HUE_CORPORA" --out "$TRAIN/base_hue" --steps 400 --lr 5e-5 \
        --warmup-steps 20 --generic-prompt-prob 0.3 --save-every 100 --threads "$THREADS" \
        --seed 0 --hue-rotation 0.5
    # The adapter's corpora in the order the committed adapter was trained with (the order sets
    # which frames each seeded batch draws).
    adapter_recipe "$TRAIN/base_hue" \
        "$DATA/finetune,$DATA/counterfactual,$DATA/dagger_d2,$DATA/finetune_views,$DATA/pretrain_tagged" \
        "$TRAIN/adapter_hue" --hue-rotation 0.5
fi

if only state_noise; then
    # The hue stage with noise on the joint-state input (docs/results/state_noise.md): the same
    # 400-step pass from the views base with --state-noise 0.02 (rad), then the adapter recipe
    # on that base with the hue stage's corpora and hue rotation:
    # checkpoints/experiments/state_noise. STATE_NOISE sets the std (0.05 was measured too);
    # SEED the seed of both steps (docs/results/precision.md measured 1: the recipe's spread).
    # Needs what STAGE=hue needs.
    VIEWS_BASE=${VIEWS_BASE:-$TRAIN/base_views}
    SIGMA=${STATE_NOISE:-0.02}
    SEED=${SEED:-0}
    NAME=$SIGMA
    [[ $SEED == 0 ]] || NAME=${SIGMA}_seed$SEED
    HUE_CORPORA=$DATA/finetune,$DATA/dagger_d2,$DATA/finetune_views,$DATA/pretrain_tagged
    cueflow train base --init "$VIEWS_BASE" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$HUE_CORPORA" --out "$TRAIN/base_state_noise_$NAME" --steps 400 \
        --lr 5e-5 --warmup-steps 20 --generic-prompt-prob 0.3 --save-every 100 \
        --threads "$THREADS" --seed "$SEED" --hue-rotation 0.5 --state-noise "$SIGMA"
    adapter_recipe "$TRAIN/base_state_noise_$NAME" \
        "$DATA/finetune,$DATA/counterfactual,$DATA/dagger_d2,$DATA/finetune_views,$DATA/pretrain_tagged" \
        "$TRAIN/adapter_state_noise_$NAME" --hue-rotation 0.5 --seed "$SEED"
fi

if only views_dagger; then
    # A DAgger round of the views pair (docs/results/steered_dagger.md, "A DAgger round of the
    # views pair", measured as a loss): it drives 120 viewpoint scenes and 120 tagged pretraining-generator scenes, the
    # re-planning labeller labels what it visits; then the views stage's pass from the tagged
    # base with both rollouts added, and the adapter recipe on that base. VIEWS_AUG adds base
    # augmentation (--channel-swap 0.5 was measured). Needs STAGE=views first (or the committed
    # checkpoints/experiments/views/{base,adapter} as VIEWS_BASE and VIEWS_ADAPTER).
    BASE_TAGGED=${BASE_TAGGED:-$TRAIN/base_tagged}
    VIEWS_BASE=${VIEWS_BASE:-$TRAIN/base_views}
    VIEWS_ADAPTER=${VIEWS_ADAPTER:-$TRAIN/adapter_views}
    views_round() {  # corpus, output folder
        [[ -f $2/meta/info.json ]] ||
            python -m cueflow_rt.sim.dagger --base "$VIEWS_BASE" --adapter "$VIEWS_ADAPTER" \
                --corpus "$1" --scenes 120 -o "$2" --beta 0.3
    }
    views_round finetune_views "$DATA/dagger_views"
    views_round pretrain_tagged "$DATA/dagger_views_tagged"
    ROLLOUTS=$DATA/dagger_views,$DATA/dagger_views_tagged
    NAME=base_vdag${VIEWS_AUG:+_aug}
    cueflow train base --init "$BASE_TAGGED" --dataset $DS:load_demo_datasets \
        --dataset-arg roots="$DATA/finetune,$DATA/dagger_d2,$DATA/finetune_views,$ROLLOUTS" \
        --out "$TRAIN/$NAME" --steps 800 --lr 5e-5 --warmup-steps 20 \
        --generic-prompt-prob 0.3 --save-every 100 --threads "$THREADS" --seed 0 ${VIEWS_AUG:-}
    adapter_recipe "$TRAIN/$NAME" \
        "$DATA/finetune,$DATA/counterfactual,$DATA/dagger_d2,$DATA/finetune_views,$ROLLOUTS" \
        "$TRAIN/adapter_${NAME#base_}"
fi

if only relabel; then
    # A base that reads its instruction (docs/results/relabel.md): the open-gripper frames of
    # the fine-tuning, viewpoint and DAgger-2 corpora, the instruction naming the scene's other
    # bag and the re-planning labeller's chunk towards it; then, from the tagged base, the views
    # stage's corpora with those frames and the language-grounding loss: 1,600 steps at W = 0.1,
    # then 2,000 with the relabelled corpora twice and W = 0.3 (base_lg2, which follows the
    # word), then 800 with phrasing noise (base_lg2_noise). Needs STAGE=views's corpora (and
    # BASE_TAGGED, as there). Not part of `all`.
    BASE_TAGGED=${BASE_TAGGED:-$TRAIN/base_tagged}
    for source in finetune finetune_views dagger_d2; do
        [[ -f $DATA/relabel_$source/meta/info.json ]] ||
            python -m cueflow_rt.sim.relabel --source "$DATA/$source" -o "$DATA/relabel_$source"
    done
    PLAIN=$DATA/finetune,$DATA/dagger_d2,$DATA/finetune_views
    RELABELLED=$DATA/relabel_finetune,$DATA/relabel_finetune_views,$DATA/relabel_dagger_d2
    language_pass() {  # init, output, corpora, steps, lr, warm-up, grounding weight, seed, flags
        local init=$1 out=$2 roots=$3 steps=$4 lr=$5 warmup=$6 weight=$7 seed=$8
        shift 8
        cueflow train base --init "$init" --dataset $DS:load_demo_datasets \
            --dataset-arg roots="$roots" --out "$TRAIN/$out" --steps "$steps" --lr "$lr" \
            --warmup-steps "$warmup" --generic-prompt-prob 0.3 --language-grounding "$weight" \
            --save-every 200 --threads "$THREADS" --seed "$seed" "$@"
    }
    language_pass "$BASE_TAGGED" base_lg "$PLAIN,$RELABELLED" 1600 1e-4 50 0.1 0
    language_pass "$TRAIN/base_lg" base_lg2 "$PLAIN,$RELABELLED,$RELABELLED" 2000 1e-4 50 0.3 1
    language_pass "$TRAIN/base_lg2" base_lg2_noise "$PLAIN,$RELABELLED,$RELABELLED" 800 5e-5 20 \
        0.3 2 --prompt-noise 0.5
fi

if only dagger_adapter; then
    # The adapter on the DAgger-2 base (docs/results/steered_dagger.md): one more round of
    # rollouts driven by that base, then the shipped adapter recipe on the fine-tuning set, its
    # counterfactuals and those rollouts. Needs STAGE=dagger first (or the committed
    # checkpoints/experiments/dagger2/base as BASE_D2). Not part of `all`.
    BASE_D2=${BASE_D2:-$TRAIN/base_dagger2}
    [[ -f $DATA/dagger_d2/meta/info.json ]] ||
        python -m cueflow_rt.sim.dagger --base "$BASE_D2" --scenes-from "$DATA/finetune" \
            -o "$DATA/dagger_d2" --rollouts 1 --beta 0.3
    adapter_recipe "$BASE_D2" "$DATA/finetune,$DATA/counterfactual,$DATA/dagger_d2" \
        "$TRAIN/adapter_d2"
fi
