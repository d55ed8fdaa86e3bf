/* Timer1 servo pulse train; see armctl_servo.h. */
#include "armctl_servo.h"

#include <Arduino.h>
#include <avr/interrupt.h>
#include <avr/io.h>

#define TICKS_PER_US 2u
#define FRAME_TICKS ((uint16_t)(SERVO_FRAME_US * TICKS_PER_US))
#define TICKS_PER_MS (1000u * TICKS_PER_US)
#define FRAME_MS (SERVO_FRAME_US / 1000u)
/* Time slot of a channel that is off: long enough for the ISR to finish before the next one. */
#define IDLE_SLOT_TICKS (50u * TICKS_PER_US)

static volatile uint8_t *port[SERVO_CHANNELS];
static uint8_t mask[SERVO_CHANNELS];
static volatile uint16_t pulse_ticks[SERVO_CHANNELS]; /* written by servo_set, read by the ISR */
static uint8_t channel;                               /* SERVO_CHANNELS = gap until frame end */
static uint16_t next_event;                           /* OCR1A value in flight */
static volatile uint16_t frame_start;                 /* Timer1 count when this frame began */
static volatile uint32_t frames;                      /* frames started since servo_init */

void servo_init(const uint8_t pins[SERVO_CHANNELS])
{
    for (uint8_t c = 0; c < SERVO_CHANNELS; c++) {
        pinMode(pins[c], OUTPUT);
        digitalWrite(pins[c], LOW);
        port[c] = portOutputRegister(digitalPinToPort(pins[c]));
        mask[c] = digitalPinToBitMask(pins[c]);
        pulse_ticks[c] = 0;
    }
    uint8_t sreg = SREG;
    cli();
    TCCR1A = 0; /* normal mode, output compare pins disconnected */
    TCCR1B = _BV(CS11);
    TCNT1 = 0;
    frame_start = 0;
    frames = 0;
    channel = SERVO_CHANNELS;
    next_event = FRAME_TICKS;
    OCR1A = next_event;
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    SREG = sreg;
}

void servo_set(const uint16_t pulses_us[SERVO_CHANNELS])
{
    uint16_t ticks[SERVO_CHANNELS];
    for (uint8_t c = 0; c < SERVO_CHANNELS; c++) {
        ticks[c] = (uint16_t)(pulses_us[c] * TICKS_PER_US);
    }
    uint8_t sreg = SREG;
    cli();
    for (uint8_t c = 0; c < SERVO_CHANNELS; c++) {
        pulse_ticks[c] = ticks[c];
    }
    SREG = sreg;
}

uint32_t servo_millis(void)
{
    uint8_t sreg = SREG;
    cli();
    uint32_t f = frames;
    uint16_t elapsed = (uint16_t)(TCNT1 - frame_start);
    SREG = sreg;
    /* elapsed may exceed one frame if the compare interrupt is pending; still exact. */
    return f * FRAME_MS + elapsed / TICKS_PER_MS;
}

ISR(TIMER1_COMPA_vect)
{
    if (channel < SERVO_CHANNELS) {
        *port[channel] &= (uint8_t)~mask[channel];
        channel++;
    } else {
        channel = 0;
        frame_start = next_event;
        frames++;
    }
    if (channel < SERVO_CHANNELS) {
        uint16_t ticks = pulse_ticks[channel];
        if (ticks != 0) {
            *port[channel] |= mask[channel];
            next_event += ticks;
        } else {
            next_event += IDLE_SLOT_TICKS;
        }
    } else {
        next_event = (uint16_t)(frame_start + FRAME_TICKS);
    }
    OCR1A = next_event;
}
