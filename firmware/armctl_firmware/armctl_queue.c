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

armctl_insert_t armctl_queue_insert(armctl_queue_t *q, uint32_t frame,
                                    const uint16_t pulses_us[ARMCTL_JOINTS])
{
    uint32_t latched;
    ARMCTL_ATOMIC { latched = q->latched; }
    int32_t offset = armctl_frame_diff(frame, latched);
    if (offset <= 0) {
        q->late++;
        return ARMCTL_LATE;
    }
    if (offset > (int32_t)q->capacity) {
        q->early++;
        return ARMCTL_EARLY;
    }
    /* Drop every entry for this frame or later, one at a time from the tail: the interrupt only
     * ever pops the head, and each step is a few instructions with interrupts off. */
    for (uint8_t more = 1; more;) {
        ARMCTL_ATOMIC
        {
            uint8_t tail = SLOT(q->head + q->count - 1u);
            more = q->count != 0 && armctl_frame_diff(q->entry[tail].frame, frame) >= 0;
            if (more) {
                q->count--;
            }
        }
    }
    armctl_insert_t result = ARMCTL_QUEUED;
    ARMCTL_ATOMIC
    {
        if (armctl_frame_diff(frame, q->latched) <= 0) {
            result = ARMCTL_LATE; /* its frame was latched while the tail was trimmed */
        } else {
            armctl_entry_t *e = &q->entry[SLOT(q->head + q->count)];
            e->frame = frame;
            memcpy(e->pulses_us, pulses_us, sizeof e->pulses_us);
            q->count++;
        }
    }
    if (result == ARMCTL_LATE) {
        q->late++;
    }
    return result;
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
