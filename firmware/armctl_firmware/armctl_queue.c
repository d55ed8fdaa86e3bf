/* The timed-target queue; see armctl_queue.h. */
#include "armctl_queue.h"

#include <string.h>

#define SLOT(i) ((uint8_t)((i) & (ARMCTL_QUEUE_LEN - 1u)))

void armctl_queue_init(armctl_queue_t *q, uint8_t capacity, uint32_t latched, uint16_t min_us,
                       uint16_t max_us)
{
    memset(q, 0, sizeof *q);
    q->capacity = capacity <= ARMCTL_QUEUE_LEN ? capacity : ARMCTL_QUEUE_LEN;
    q->latched = latched;
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
        q->min_us[j] = min_us;
        q->max_us[j] = max_us;
    }
}

/* Whether `frame`, already latched, played exactly these pulses from an entry (main loop). */
static uint8_t is_played_copy(armctl_queue_t *q, uint32_t frame, const uint16_t pulses_us[ARMCTL_JOINTS])
{
    uint8_t same;
    ARMCTL_ATOMIC
    {
        uint8_t slot = frame & (ARMCTL_PLAYED_LEN - 1u);
        const armctl_entry_t *p = &q->history[slot];
        same = (q->history_set >> slot & 1u) && p->frame == frame &&
               memcmp(p->pulses_us, pulses_us, sizeof p->pulses_us) == 0;
    }
    return same;
}

/* A late entry: a copy of what its frame played changes nothing; anything else is counted. */
static armctl_insert_t refuse_late(armctl_queue_t *q, uint32_t frame, const uint16_t pulses_us[ARMCTL_JOINTS])
{
    if (is_played_copy(q, frame, pulses_us)) {
        return ARMCTL_COPY;
    }
    q->late++;
    return ARMCTL_LATE;
}

armctl_insert_t armctl_queue_insert(armctl_queue_t *q, uint32_t frame,
                                    const uint16_t pulses_us[ARMCTL_JOINTS])
{
    uint32_t latched;
    ARMCTL_ATOMIC { latched = q->latched; }
    int32_t offset = armctl_frame_diff(frame, latched);
    if (offset <= 0) {
        return refuse_late(q, frame, pulses_us);
    }
    if (offset > (int32_t)q->capacity) {
        q->early++;
        return ARMCTL_EARLY;
    }
    /* Drop every entry for a later frame, one at a time from the tail: the interrupt only ever pops
     * the head, and each step is a few instructions with interrupts off. An entry for this very
     * frame stays until it is overwritten below, so the latch never finds it missing meanwhile. */
    for (uint8_t more = 1; more;) {
        ARMCTL_ATOMIC
        {
            uint8_t tail = SLOT(q->head + q->count - 1u);
            more = q->count != 0 && armctl_frame_diff(q->entry[tail].frame, frame) > 0;
            if (more) {
                q->count--;
            }
        }
    }
    uint8_t late = 0;
    ARMCTL_ATOMIC
    {
        armctl_entry_t *tail = &q->entry[SLOT(q->head + q->count - 1u)];
        if (armctl_frame_diff(frame, q->latched) <= 0) {
            late = 1; /* its frame was latched while the tail was trimmed */
        } else if (q->count != 0 && tail->frame == frame) {
            memcpy(tail->pulses_us, pulses_us, sizeof tail->pulses_us);
        } else {
            armctl_entry_t *e = &q->entry[SLOT(q->head + q->count)];
            e->frame = frame;
            memcpy(e->pulses_us, pulses_us, sizeof e->pulses_us);
            q->count++;
        }
    }
    return late ? refuse_late(q, frame, pulses_us) : ARMCTL_QUEUED;
}

void armctl_queue_clear(armctl_queue_t *q)
{
    ARMCTL_ATOMIC
    {
        q->count = 0;
        q->streaming = 0;
        q->underrun = 0;
    }
}

static uint16_t clamp(uint16_t v, uint16_t lo, uint16_t hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

void armctl_queue_set_range(armctl_queue_t *q, const uint16_t min_us[ARMCTL_JOINTS],
                            const uint16_t max_us[ARMCTL_JOINTS])
{
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
        ARMCTL_ATOMIC
        {
            q->min_us[j] = min_us[j];
            q->max_us[j] = max_us[j];
            uint16_t *held = &q->widths_us[q->latched & 1u][j];
            if (*held != 0) {
                *held = clamp(*held, min_us[j], max_us[j]);
            }
        }
    }
}

uint8_t armctl_queue_ahead(const armctl_queue_t *q, uint32_t frame)
{
    int32_t ahead = 0;
    ARMCTL_ATOMIC
    {
        if (q->count != 0) {
            ahead = armctl_frame_diff(q->entry[SLOT(q->head + q->count - 1u)].frame, frame);
        }
    }
    return ahead <= 0 ? 0 : ahead > 255 ? 255 : (uint8_t)ahead;
}

const uint16_t *armctl_queue_latch(armctl_queue_t *q)
{
    uint32_t frame = q->latched + 1u;
    q->latched = frame;
    uint16_t *out = q->widths_us[frame & 1u];
    const uint16_t *prev = q->widths_us[(frame - 1u) & 1u];
    /* Entries for earlier frames cannot exist (insert refuses them); drop one defensively. */
    if (q->count != 0 && armctl_frame_diff(q->entry[q->head].frame, frame) < 0) {
        q->head = SLOT(q->head + 1u);
        q->count--;
    }
    if (q->count != 0 && q->entry[q->head].frame == frame) {
        const armctl_entry_t *e = &q->entry[q->head];
        for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
            out[j] = clamp(e->pulses_us[j], q->min_us[j], q->max_us[j]);
        }
        q->history[frame & (ARMCTL_PLAYED_LEN - 1u)] = *e;
        q->history_set |= (uint8_t)(1u << (frame & (ARMCTL_PLAYED_LEN - 1u)));
        q->head = SLOT(q->head + 1u);
        q->count--;
        q->streaming = 1;
        q->underrun = 0;
        q->played = 1;
        return out;
    }
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
        out[j] = prev[j];
    }
    q->underrun = q->streaming;
    if (q->underrun) {
        q->underruns++;
    }
    return out;
}
