/*
 * Interrupt-driven hobby-servo driver on Timer1 (ATmega328P at 16 MHz).
 *
 * Timer1 free-runs at 2 MHz (prescaler 8, 0.5 us ticks). The compare-A interrupt walks the
 * channels one after another: it lowers the pin of the channel whose pulse ended and raises the
 * next one, then waits for the 20 ms frame to end. Pins are any digital pins. A channel whose
 * pulse is 0 is never raised. Timer1 also provides the millisecond clock (servo_millis), so the
 * Arduino Timer0 interrupt can be switched off and never delays a servo edge.
 */
#ifndef ARMCTL_SERVO_H
#define ARMCTL_SERVO_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define SERVO_CHANNELS 4
#define SERVO_FRAME_US 20000u

/* Configure the pins as outputs driven low and start Timer1. Takes over Timer1 entirely. */
void servo_init(const uint8_t pins[SERVO_CHANNELS]);

/* New pulse widths in us (1 us resolution, 0 = channel off), used from the next 20 ms frame on. */
void servo_set(const uint16_t pulses_us[SERVO_CHANNELS]);

/* Milliseconds since servo_init, derived from Timer1; wraps after 49.7 days. */
uint32_t servo_millis(void);

#ifdef __cplusplus
}
#endif

#endif
